"""scripts/gpu_smoke.sh: its CPU --tiny mode end to end, and the refusal without a GPU (the GPU mode is not run here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _smoke(*args: str, timeout: int = 480) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "2", "TQDM_DISABLE": "1"}
    return subprocess.run(["bash", str(REPO / "scripts" / "gpu_smoke.sh"), *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_tiny_mode_runs_every_phase(tmp_path: Path) -> None:
    res = _smoke("--tiny", "--json", str(tmp_path / "smoke.json"))
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads((tmp_path / "smoke.json").read_text())
    ph = out["phases"]
    assert ph["warmstart"]["steps"] == 2 and ph["warmstart"]["tokens"] > 0 and len(ph["warmstart"]["loss"]) == 2
    assert 0 < ph["refine"]["generated_tokens"] <= 2 * 2 * 8  # demos x K x new tokens (end token included)
    assert 0 < ph["predict"]["generated_tokens"] <= 2 * 8 and ph["predict"]["rows"] == 2
    assert all(ph[k]["tokens_per_s"] > 0 for k in ("warmstart", "warmstart_ckpt", "refine", "predict"))
    assert out["trainable"] > 0 and out["parameters"] > out["trainable"]
    assert ph["warmstart_ckpt"]["checkpointing"] and not ph["warmstart"]["checkpointing"]
    assert ph["warmstart_ckpt"]["saved"] == ["checkpoint-1", "checkpoint-2"]  # a resumable checkpoint per step
    assert len(ph["warmstart_ckpt"]["loss"]) == 2
    # the bounded sampler (1 row per pass) gives the candidates and scores of one pass
    assert ph["refine"]["rows_per_pass"] == 1 and ph["refine_one_pass"]["rows_per_pass"] == 4
    assert ph["refine"]["same_candidates_as_one_pass"] == "4/4" and ph["refine"]["max_abs_log_q_diff"] == 0.0
    for name in ("warmstart", "warmstart_ckpt", "refine", "refine_one_pass", "predict"):
        assert ph[name]["estimate_gib"] > 0 and ph[name]["estimate_shape"]
        assert f"  {name}" in res.stdout
    assert "tokens/s" in res.stdout and "peak GPU memory" in res.stdout and "estimate" in res.stdout
    assert "bounded sampler: 1 rows per pass vs one pass: 4/4 candidates identical" in res.stdout


def test_gpu_mode_refuses_without_cuda() -> None:
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a GPU is present: the refusal path does not apply")
    res = _smoke(timeout=120)
    assert res.returncode == 1 and "no CUDA device (use --tiny" in res.stderr
