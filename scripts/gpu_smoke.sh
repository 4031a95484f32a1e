#!/usr/bin/env bash
# GPU smoke test: the real Qwen3-VL-4B architecture with random bf16 weights on one GPU, a few warmstart steps, one
# refine batch and one predict batch; prints tokens/s and peak memory per phase (scripts/gpu_smoke.py explains).
# Usage: bash scripts/gpu_smoke.sh [--steps N] [--batch-size B] [--json out.json]
#        bash scripts/gpu_smoke.sh --tiny          # the same phases on CPU with the tiny model (seconds)
# Needs the engine install (pip install -e ".[engine]" with a CUDA torch); no checkpoint, no network.
# SMOKE_TIMEOUT_S (default 480 = 8 minutes) bounds the run; PYTHON picks the interpreter (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [[ -z "$PY" ]]; then
  if [[ -x .venv/bin/python ]]; then PY=.venv/bin/python; else PY=python3; fi
fi
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false MPLBACKEND=Agg
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [[ " $* " != *" --tiny "* ]] && command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
fi
exec timeout "${SMOKE_TIMEOUT_S:-480}" "$PY" scripts/gpu_smoke.py "$@"
