"""Two processes resolving the tiny base on one fresh data root: one builds it, the other waits and reuses it
(never a second build that would change the base under the first run)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

REPO = Path(__file__).resolve().parents[2]

RESOLVE = """
import logging, sys
logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
from rbencore_nav.core.records import primitive_set
from rbencore_nav.recipe.base import resolve_base
from rbencore_nav.recipe.config import load_config
cfg = load_config(None, ["model.tiny_hidden=16", "model.tiny_layers=1", "model.tiny_heads=2", "model.tiny_vocab=300"])
print("BASE", resolve_base(cfg, sys.argv[1], [], primitive_set("driving")), flush=True)
"""

HOLD = """
import sys
from rbencore_nav.core.locks import folder_lock
with folder_lock(sys.argv[1]):
    print("locked", flush=True)
    sys.stdin.readline()
"""


def test_two_processes_build_the_base_once(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "TRANSFORMERS_VERBOSITY": "error"}
    root = tmp_path / "root"
    hold = subprocess.Popen([sys.executable, "-c", HOLD, str(root / "base")], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    assert hold.stdout.readline().strip() == "locked"
    runs = [subprocess.Popen([sys.executable, "-c", RESOLVE, str(root)], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env) for _ in range(2)]
    waiting = 0
    for r in runs:  # both reach the lock and say whom they wait for before the holder lets go
        for line in r.stdout:
            if f"base cache {root / 'base'} is in use by PID {hold.pid}" in line:
                waiting += 1
                break
    assert waiting == 2
    hold.communicate("go\n", timeout=60)
    outs = [r.communicate(timeout=600)[0] for r in runs]
    assert [r.returncode for r in runs] == [0, 0], outs
    bases = {line.split(" ", 1)[1] for out in outs for line in out.splitlines() if line.startswith("BASE ")}
    assert len(bases) == 1
    assert sum("(built by another process)" in out for out in outs) == 1
    assert [p.name.startswith("tiny-") for p in (root / "base").iterdir() if not p.name.startswith(".")] == [True]
