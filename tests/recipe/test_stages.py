"""The stages on the tiny model: warmstart, refine (resumable, rank-sharded), bootstrap, predict, eval."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.recipe.stages import STAGE_FILE, run_refine, run_train_stage


def test_warmstart_record_and_adapter(tiny_recipe: dict) -> None:
    rec, warm = tiny_recipe["warm"], tiny_recipe["warm_dir"]
    assert rec["stage"] == "warmstart" and rec["train"]["steps"] == 3
    assert set(rec["sequence_kinds"]) <= {"prior", "posterior"} and sum(rec["sequence_kinds"].values()) == 8
    assert (warm / "adapter" / "adapter_model.safetensors").is_file()
    assert "trained 3 steps" in (warm / "log.txt").read_text()
    saved = json.loads((warm / STAGE_FILE).read_text())
    assert saved["config"]["recipe"]["warmstart"]["d"] == 0.5 and saved["env"]["versions"]["torch"]


def test_finished_stage_is_skipped(tiny_recipe: dict, tiny_cfg) -> None:
    d = tiny_recipe
    before = (d["warm_dir"] / "adapter" / "adapter_model.safetensors").stat().st_mtime_ns
    again = run_train_stage(tiny_cfg, "warmstart", d["warm_dir"], d["data"], d["base"])
    assert again["config_hash"] == d["warm"]["config_hash"]
    assert (d["warm_dir"] / "adapter" / "adapter_model.safetensors").stat().st_mtime_ns == before


def test_refine_bootstrap_predict(tiny_recipe: dict, tiny_cfg, tmp_path: Path) -> None:
    from rbencore_nav.evaluation.planning import evaluate_planning_files
    from rbencore_nav.recipe.predict import predict_run

    d = tiny_recipe
    out = run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
    rows = [json.loads(x) for x in (tmp_path / "refine" / "refined.jsonl").read_text().splitlines()]
    assert [r["demo_id"] for r in rows] == [x.id for x in d["data"].train]
    assert all(abs(sum(r["weights"]) - 1) < 1e-9 and len(r["candidates"]) == 3 for r in rows)
    names = [p["name"] for p in out["primitive_stats"]["primitives"]]
    assert names == [t.name for t in d["data"].types]
    boot = run_train_stage(tiny_cfg, "bootstrap", tmp_path / "boot", d["data"], d["base"],
                           refined=str(tmp_path / "refine" / "refined.jsonl"))
    assert boot["sequence_kinds"] == {"prior": 4}
    summary = predict_run(tmp_path / "boot", list(d["data"].val), tmp_path / "pred", max_new_tokens=16)
    assert summary["n_samples"] == 3 and 0 <= summary["n_parse_failed"] <= 3
    preds = json.loads((tmp_path / "pred" / "predictions.json").read_text())
    assert sorted(preds) == sorted(x.id for x in d["data"].val)
    assert all(np.asarray(v).shape == (6, 2) for v in preds.values())
    rep = evaluate_planning_files("uniad", tmp_path / "pred" / "predictions.json", d["data"].eval_gt,
                                  allow_missing=True)
    assert rep.counts["n_valid"] == 3


def test_bootstrap_requires_refined(tiny_recipe: dict, tiny_cfg, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs the refined traces"):
        run_train_stage(tiny_cfg, "bootstrap", tmp_path / "b", tiny_recipe["data"], tiny_recipe["base"])


def _refine_cli(args: list[str], nproc: int) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    if nproc == 1:
        cmd = [sys.executable, "-m", "rbencore_nav.cli.main", "refine", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "rbencore_nav.cli.main", "refine", *args]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.mark.slow
def test_torchrun_two_processes_give_the_same_refined_set(tiny_recipe: dict, recipe_cli_args, tmp_path: Path) -> None:
    _refine_cli(recipe_cli_args(tmp_path / "one"), 1)
    _refine_cli(recipe_cli_args(tmp_path / "two"), 2)
    one = (tmp_path / "one" / "refined.jsonl").read_text()
    two = (tmp_path / "two" / "refined.jsonl").read_text()
    assert one == two and len(one.splitlines()) == 4
    assert (tmp_path / "two" / "refined.rank1-of-2.jsonl").is_file()


def test_refine_resumes_after_interruption(tiny_recipe: dict, tiny_cfg, tmp_path: Path) -> None:
    d = tiny_recipe
    full = tmp_path / "full"
    run_refine(tiny_cfg, d["warm_dir"], full, d["data"])
    shard = full / "refined.rank0-of-1.jsonl"
    lines = shard.read_text().splitlines(keepends=True)
    cut = tmp_path / "cut"
    cut.mkdir()
    # a kill after two records, in the middle of writing the third
    (cut / shard.name).write_text("".join(lines[:2]) + lines[2][: len(lines[2]) // 2])
    run_refine(tiny_cfg, d["warm_dir"], cut, d["data"])
    assert (cut / shard.name).read_text() == shard.read_text()
    assert (cut / "refined.jsonl").read_text() == (full / "refined.jsonl").read_text()
