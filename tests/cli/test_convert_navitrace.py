"""``convert navitrace`` end to end on the synthetic NaviTrace sample, offline (precomputed backend)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from rbencore_nav.cli.convert import navitrace as convert_navitrace
from rbencore_nav.core.records import NAVIGATION_PRIMITIVES, Demonstration
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.navitrace.convert import image_filename
from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples
from rbencore_nav.evaluation.navitrace_parquet import iter_navitrace


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):
    return make_navitrace_samples(tmp_path_factory.mktemp("ntc"), n=5, seed=2, n_test=1)


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="convert navitrace")
    convert_navitrace.add_arguments(parser)
    return convert_navitrace.run(parser.parse_args(argv))


def _argv(dataset, out, *extra: str) -> list[str]:
    return ["--parquet", str(dataset.root), "--out", str(out), "--backend", "precomputed",
            "--responses", str(dataset.responses), *extra]


def test_convert_writes_demos_images_report(tmp_path, dataset, capsys):
    out = tmp_path / "run"
    assert _run(_argv(dataset, out, "--batch-size", "4")) == 0
    samples = list(iter_navitrace(dataset.root, split="validation"))
    demos = [Demonstration.from_dict(d) for _, d in iter_jsonl(out / "demos.jsonl")]
    assert [d.id for d in demos] == [f"{s.sample_id}|{e}" for s in samples for e in s.embodiments]
    by_id = {s.sample_id: s for s in samples}
    for d in demos:
        s = by_id[d.meta["sample_id"]]
        np.testing.assert_allclose(d.action, s.gt_traces(d.context.embodiment)[0] / [s.width, s.height])
        assert (out / d.context.images[0]).read_bytes() == s.image_bytes
        assert set(d.primitives) <= {t.name for t in NAVIGATION_PRIMITIVES} and "Terrain" in d.primitives
        assert set(d.meta["vqa"]) == {"missing", "repeated", "unclosed", "extra_tags", "empty"}
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(image_filename(s) for s in samples)
    report = json.loads((out / "report.json").read_text())
    assert report["n_samples"] == 5 and report["n_demos"] == len(demos) and report["split"] == "validation"
    assert report["eval"]["gt_parquet"] == str(dataset.root.resolve())
    assert report["eval"]["demo_ids"] == [d.id for d in demos]
    vqa = report["vqa"]
    assert vqa["n_failed"] == 0 and vqa["n_backend_calls"] == -(-len(demos) // 4)
    weather = vqa["per_primitive"]["Weather"]
    assert weather["missing"] == sum("Weather" not in d.primitives for d in demos) > 0
    assert {"missing", "unclosed", "repeated"} <= {k for i in vqa["issues"] for k in i}
    assert report["env"]["versions"]["rbencore-nav"] and report["config"]["backend"] == "precomputed"
    assert "Weather" in capsys.readouterr().out
    first = (out / "demos.jsonl").read_bytes()
    assert _run(_argv(dataset, out)) == 0  # resumed from the cache: zero backend calls, same demos
    assert json.loads((out / "report.json").read_text())["vqa"]["n_backend_calls"] == 0
    assert (out / "demos.jsonl").read_bytes() == first


def test_convert_limit_and_failures(tmp_path, dataset):
    assert _run(_argv(dataset, tmp_path / "lim", "--limit", "2")) == 0
    assert json.loads((tmp_path / "lim" / "report.json").read_text())["n_samples"] == 2
    lines = dataset.responses.read_text().splitlines()
    partial = tmp_path / "partial.jsonl"
    partial.write_text("\n".join(lines[1:]) + "\n")
    argv = ["--parquet", str(dataset.root), "--out", str(tmp_path / "f"), "--backend", "precomputed",
            "--responses", str(partial)]
    assert _run(argv) == 1
    report = json.loads((tmp_path / "f" / "report.json").read_text())
    missing = json.loads(lines[0])
    assert [(f["sample_id"], f["embodiment"]) for f in report["vqa"]["failures"]] == [
        (missing["sample_id"], missing["embodiment"])]
    assert f"{missing['sample_id']}|{missing['embodiment']}" not in report["eval"]["demo_ids"]
    assert _run(argv + ["--max-failed-frac", "0.5"]) == 0


def test_convert_usage_errors(tmp_path, dataset):
    with pytest.raises(SystemExit, match="needs --responses"):
        _run(["--parquet", str(dataset.root), "--out", str(tmp_path), "--backend", "precomputed"])
    with pytest.raises(SystemExit, match="needs --base-url"):
        _run(["--parquet", str(dataset.root), "--out", str(tmp_path), "--backend", "openai"])
    with pytest.raises(FileNotFoundError, match="model path"):
        _run(["--parquet", str(dataset.root), "--out", str(tmp_path), "--backend", "transformers",
              "--model-path", str(tmp_path / "none")])
    with pytest.raises(ValueError, match="no ground truth"):
        _run(_argv(dataset, tmp_path / "t", "--split", "test"))
    parser = argparse.ArgumentParser()
    convert_navitrace.add_arguments(parser)
    assert "--model-path" in parser.format_help() and "--responses" in parser.format_help()


def test_convert_via_main(tmp_path, dataset):
    import pyarrow.parquet as pq

    from rbencore_nav.cli.main import main

    assert main(["convert", "navitrace", *_argv(dataset, tmp_path / "m", "--limit", "1")]) == 0
    first = pq.read_table(dataset.parquet).slice(0, 1).to_pylist()[0]  # the parquet row, read directly
    ids = [d["id"] for _, d in iter_jsonl(tmp_path / "m" / "demos.jsonl")]
    assert ids == [f"{first['sample_id']}|{e}" for e in first["embodiments"]]
    report = json.loads((tmp_path / "m" / "report.json").read_text())
    assert (report["n_samples"], report["n_demos"]) == (1, len(first["embodiments"]))


def test_convert_hand_instance_fields(tmp_path, hand_navitrace):
    """One scenario, two embodiments, hand-written responses: every value of the demos is known."""
    from rbencore_nav.cli.main import main

    h = hand_navitrace
    out = tmp_path / "conv"
    assert main(["convert", "navitrace", "--parquet", str(h.root), "--out", str(out), "--backend", "precomputed",
                 "--responses", str(h.responses), "--max-failed-frac", "0"]) == 0
    demos = [Demonstration.from_dict(d) for _, d in iter_jsonl(out / "demos.jsonl")]
    assert [d.id for d in demos] == ["hand_000|Human", "hand_000|Bicycle"]
    # action = GT #1 of the embodiment / (W, H) = / (100, 80): Human's first GT is the far one (x = 10 px)
    np.testing.assert_allclose(demos[0].action, [[0.1, 0.875], [0.1, 0.125]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(demos[1].action, [[0.5, 0.875], [0.5, 0.125]], rtol=0, atol=1e-15)
    assert demos[0].primitives == {"Terrain": "Flat Human.", "Plan": "Step 1: Go."}
    assert demos[1].primitives == {"Terrain": "Flat Bicycle.", "Plan": "Step 1: Go."}
    assert (demos[0].context.embodiment, demos[0].context.task) == ("Human", "Go straight")
    report = json.loads((out / "report.json").read_text())
    assert (report["n_samples"], report["n_demos"], report["vqa"]["n_failed"]) == (1, 2, 0)
    per = report["vqa"]["per_primitive"]
    assert per["Terrain"]["present"] == per["Plan"]["present"] == 2
    assert [per[n]["missing"] for n in ("Obstacles", "Affordances", "Move", "Social", "Counterfactuals",
                                        "Weather")] == [2] * 6
