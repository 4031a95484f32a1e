"""The stages on the tiny model: warmstart, refine (resumable, rank-sharded), bootstrap, predict, eval."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.recipe.config import load_config
from rbencore_nav.recipe.stages import (
    STAGE_FILE,
    WARMSTART_SECTIONS,
    RefinedTraces,
    adapter_digest,
    run_refine,
    run_train_stage,
)

REPO = Path(__file__).resolve().parents[2]
TINY_OVERRIDES = ["data.max_train=4", "data.max_val=3", "warmstart.m=2", "train.max_steps=3", "train.batch_size=4",
                  "train.time_budget_s=0", "refine.k=3", "refine.max_new_tokens=24", "predict.max_new_tokens=32",
                  "predict.batch_size=4"]


def test_warmstart_record_and_adapter(tiny_recipe: dict) -> None:
    rec, warm = tiny_recipe["warm"].record, tiny_recipe["warm_dir"]
    assert tiny_recipe["warm"].run_dir == warm and rec["stage"] == "warmstart" and rec["train"]["steps"] == 3
    assert set(rec["sequence_kinds"]) <= {"prior", "posterior"} and sum(rec["sequence_kinds"].values()) == 8
    assert (warm / "adapter" / "adapter_model.safetensors").is_file()
    assert "warm: 3 steps in " in (warm / "log.txt").read_text()  # the stage's one console line, also in its log
    saved = json.loads((warm / STAGE_FILE).read_text())
    assert saved["config"]["recipe"]["warmstart"]["d"] == 0.5 and saved["env"]["versions"]["torch"]
    assert tuple(saved["config"]["recipe"]) == WARMSTART_SECTIONS  # the study's per-value rule reads this list


def test_finished_stage_is_skipped_by_its_recorded_hash(tiny_recipe: dict, tiny_cfg) -> None:
    d = tiny_recipe
    assert d["warm"].reused is False
    digest = adapter_digest(d["warm_dir"])
    again = run_train_stage(tiny_cfg, "warmstart", d["warm_dir"], d["data"], d["base"])
    assert again.reused is True and again.config_hash == d["warm"].config_hash and again.record == d["warm"].record
    assert adapter_digest(d["warm_dir"]) == digest
    # a field no training stage depends on does not change the stage's identity
    other = load_config(REPO / "configs" / "tiny_driving.yaml", [*TINY_OVERRIDES, "refine.k=5", "predict.batch_size=2"])
    assert run_train_stage(other, "warmstart", d["warm_dir"], d["data"], d["base"]).reused is True


def test_changed_config_or_input_is_refused_unless_overwrite(tiny_recipe: dict, tmp_path: Path) -> None:
    import shutil

    d = tiny_recipe
    run = tmp_path / "warm"
    shutil.copytree(d["warm_dir"], run)
    changed = load_config(REPO / "configs" / "tiny_driving.yaml", [*TINY_OVERRIDES, "train.lr=0.01"])
    with pytest.raises(ValueError, match=r"another config or other inputs \(recipe\.train\.lr\); pass --overwrite"):
        run_train_stage(changed, "warmstart", run, d["data"], d["base"])
    fewer = dataclasses.replace(d["data"], train=d["data"].train[:3])
    with pytest.raises(ValueError, match=r"\(data\)"):
        run_train_stage(load_config(REPO / "configs" / "tiny_driving.yaml", TINY_OVERRIDES), "warmstart", run,
                        fewer, d["base"])
    rec = run_train_stage(changed, "warmstart", run, d["data"], d["base"], overwrite=True)
    assert rec.reused is False and rec.record["config"]["recipe"]["train"]["lr"] == 0.01
    assert adapter_digest(run) != adapter_digest(d["warm_dir"])


def test_refine_bootstrap_predict(tiny_recipe: dict, tiny_cfg, tmp_path: Path) -> None:
    from rbencore_nav.api import evaluate
    from rbencore_nav.recipe.predict import predict_run

    d = tiny_recipe
    out = run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
    rows = [json.loads(x) for x in (tmp_path / "refine" / "refined.jsonl").read_text().splitlines()]
    assert [r["demo_id"] for r in rows] == [x.id for x in d["data"].train]
    assert all(abs(sum(r["weights"]) - 1) < 1e-9 and len(r["candidates"]) == 3 for r in rows)
    names = [p["name"] for p in out.record["primitive_stats"]["primitives"]]
    assert names == [t.name for t in d["data"].types]
    # the refined traces in memory are the file's records (the bootstrap trains on them without re-reading)
    assert out.refined.records == RefinedTraces.read(tmp_path / "refine" / "refined.jsonl").records
    assert [r.demo_id for r in out.refined.records] == [x.id for x in d["data"].train]
    boot = run_train_stage(tiny_cfg, "bootstrap", tmp_path / "boot", d["data"], d["base"], refined=out.refined)
    assert boot.record["sequence_kinds"] == {"prior": 4}
    n_bad = sum(not r["candidates"][r["index"]]["well_formed"] for r in rows)
    assert boot.record["n_malformed"] == n_bad  # drawn candidates not well formed are trained as sampled text
    again = run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])  # reused: the file read back
    assert again.reused and again.refined.records == out.refined.records
    reread = RefinedTraces.read(tmp_path / "refine" / "refined.jsonl")
    assert run_train_stage(tiny_cfg, "bootstrap", tmp_path / "boot", d["data"], d["base"], refined=reread).reused
    result = predict_run(tmp_path / "boot", list(d["data"].val), tmp_path / "pred",
                         dataclasses.replace(tiny_cfg.predict, max_new_tokens=16))
    summary = result.summary
    rows_p = [json.loads(x) for x in (tmp_path / "pred" / "predictions.jsonl").read_text().splitlines()]
    per = [json.loads(x) for x in (tmp_path / "pred" / "per_sample.jsonl").read_text().splitlines()]
    assert [r["token"] for r in rows_p] == [x.id for x in d["data"].val]
    assert [r["parse_failed"] for r in rows_p] == [r["parse_failed"] for r in per]
    assert [p.to_dict() for p in result.predictions] == per  # the predictions in memory are the per-sample rows
    assert summary["n_samples"] == 3 and summary["n_parse_failed"] == sum(r["parse_failed"] for r in per)
    for r in rows_p:  # a failed parse carries the stationary fallback, a parsed one the model's numbers
        assert np.asarray(r["trajectory"]).shape == (6, 2)
        assert (not np.asarray(r["trajectory"]).any()) if r["parse_failed"] else True
    [rep] = evaluate("uniad", tmp_path / "pred" / "predictions.jsonl", d["data"].eval_gt, allow_missing=True)
    assert rep.counts.n_valid == 3 and rep.counts.n_fallback == summary["n_parse_failed"]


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
    out = run_refine(tiny_cfg, d["warm_dir"], cut, d["data"])
    assert (cut / shard.name).read_text() == shard.read_text()
    assert (cut / "refined.jsonl").read_text() == (full / "refined.jsonl").read_text()
    # the two complete records were reused, the torn third and the fourth were written again
    shard_rep = out.record["shard"]
    assert (shard_rep["n_resumed"], shard_rep["n_written"], shard_rep["truncated_bytes"]) == \
        (2, 2, len(lines[2][: len(lines[2]) // 2].encode()))


def test_a_refine_folder_from_another_sampler_or_format_is_not_reused(tiny_recipe: dict, tiny_cfg, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from rbencore_nav.encore import runner
    from rbencore_nav.models import reasoner

    d = tiny_recipe
    first = run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
    assert (first.record["config"]["sampler"], first.record["config"]["format"]) == \
        (reasoner.SAMPLER_VERSION, runner.REFINE_FORMAT_VERSION)
    line = json.loads((tmp_path / "refine" / "refined.jsonl").read_text().splitlines()[0])
    assert line["run"]["sampler"] == reasoner.SAMPLER_VERSION and line["run"]["format"] == runner.REFINE_FORMAT_VERSION
    assert run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"]).reused
    monkeypatch.setattr(reasoner, "SAMPLER_VERSION", reasoner.SAMPLER_VERSION + 1)  # a newer sampler
    with pytest.raises(ValueError, match=r"another config or other inputs \(sampler\)"):
        run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
    monkeypatch.undo()
    monkeypatch.setattr(runner, "REFINE_FORMAT_VERSION", runner.REFINE_FORMAT_VERSION + 1)
    with pytest.raises(ValueError, match=r"\(format\)"):
        run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
    # an interrupted shard of the old format is not resumed either: its lines name another run
    (tmp_path / "refine" / "stage.json").unlink()
    (tmp_path / "refine" / "refined.jsonl").unlink()
    with pytest.raises(ValueError, match="comes from run"):
        run_refine(tiny_cfg, d["warm_dir"], tmp_path / "refine", d["data"])
