"""A training run killed with SIGKILL mid-run resumes from its latest checkpoint to exactly the adapter of an
uninterrupted run (optimizer, scheduler, RNG and data order restored; one torch thread per process)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from rbencore_nav.models.training import CheckpointPolicy, ShuffledLengthGroupedSampler, resume_checkpoint

REPO = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("resume_worker.py")


def _run(tiny_ckpt, image_dir, out: Path, kill_at: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    return subprocess.run([sys.executable, str(WORKER), str(tiny_ckpt), str(image_dir), str(out), str(kill_at)],
                          env=env, capture_output=True, text=True, timeout=600)


def test_sigkilled_training_resumes_to_the_uninterrupted_adapter(tiny_ckpt, image_dir, tmp_path):
    whole = _run(tiny_ckpt, image_dir, tmp_path / "whole", 0)
    assert whole.returncode == 0, whole.stderr[-2000:]
    killed = _run(tiny_ckpt, image_dir, tmp_path / "resumed", 5)
    assert killed.returncode == -signal.SIGKILL
    run = tmp_path / "resumed"
    assert sorted(p.name for p in run.glob("checkpoint-*")) == ["checkpoint-2", "checkpoint-4"]
    assert not (run / "adapter").exists()
    ckpt4 = run / "checkpoint-4"
    assert {"optimizer.pt", "scheduler.pt", "trainer_state.json", "adapter_model.safetensors"} <= \
        {p.name for p in ckpt4.iterdir()}
    assert any(p.name.startswith("rng_state") for p in ckpt4.iterdir())
    resumed = _run(tiny_ckpt, image_dir, run, 0)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming the interrupted training from" in resumed.stderr and "checkpoint-4" in resumed.stderr
    a = load_file(tmp_path / "whole" / "adapter" / "adapter_model.safetensors")
    b = load_file(run / "adapter" / "adapter_model.safetensors")
    assert set(a) == set(b) and len(a) > 0
    for name in a:
        assert (a[name] == b[name]).all(), name
    rep_a = json.loads((tmp_path / "whole" / "train_report.json").read_text())
    rep_b = json.loads((run / "train_report.json").read_text())
    assert rep_a["steps"] == rep_b["steps"] == 7
    assert rep_a["loss_curve"] == rep_b["loss_curve"]  # the resumed run's log history includes steps 1-4


def test_checkpoints_of_another_training_are_refused_or_discarded(tmp_path):
    (tmp_path / "checkpoint-3").mkdir()
    (tmp_path / "checkpoints.json").write_text(json.dumps({"identity": "old"}))
    assert resume_checkpoint(tmp_path, CheckpointPolicy(save_steps=2, identity="old")) == str(tmp_path / "checkpoint-3")
    with pytest.raises(ValueError, match="checkpoints \\(checkpoint-3\\) of another config"):
        resume_checkpoint(tmp_path, CheckpointPolicy(save_steps=2, identity="new"))
    assert resume_checkpoint(tmp_path, CheckpointPolicy(save_steps=2, identity="new", discard_stale=True)) is None
    assert not (tmp_path / "checkpoint-3").exists()
    assert json.loads((tmp_path / "checkpoints.json").read_text()) == {"identity": "new"}
    assert resume_checkpoint(tmp_path / "none", CheckpointPolicy()) is None  # save_steps 0: never resumes


def test_sampler_epoch_order_depends_on_seed_and_epoch_only():
    lengths = [5, 3, 8, 1, 9, 2, 7, 4]
    run = ShuffledLengthGroupedSampler(lengths, 2, seed=3, mega_batches=2)
    epochs = [list(run) for _ in range(3)]  # successive epochs without set_epoch
    assert sorted(epochs[0]) == list(range(8)) and epochs[0] != epochs[1]
    fresh = ShuffledLengthGroupedSampler(lengths, 2, seed=3, mega_batches=2)
    fresh.set_epoch(2)
    assert list(fresh) == epochs[2]
    fresh.set_epoch(0)
    assert list(fresh) == epochs[0]
    assert list(ShuffledLengthGroupedSampler(lengths, 2, seed=4, mega_batches=2)) != epochs[0]


def test_report_to_needs_its_package(monkeypatch):
    import importlib.util

    from rbencore_nav.cli.contract import classify
    from rbencore_nav.models.training import check_report_to

    check_report_to("none")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in ("wandb", "tensorboard",
                                                                                        "tensorboardX")
                        else real(name, *a))
    with pytest.raises(ImportError, match="pip install wandb") as exc:
        check_report_to("wandb")
    assert classify(exc.value)[0] == 2
    with pytest.raises(ImportError, match="pip install tensorboard"):
        check_report_to("tensorboard")
    with pytest.raises(ValueError, match="report_to must be one of"):
        check_report_to("mlflow")
