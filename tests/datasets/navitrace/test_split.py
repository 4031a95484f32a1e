"""Scene-grouped NaviTrace holdout: split.json from `convert navitrace --holdout`, read by the recipe, eval, predict."""

from __future__ import annotations

import argparse
import hashlib
import io
import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from PIL import Image

from rbencore_nav.cli.convert import navitrace as convert_navitrace
from rbencore_nav.core.records import Demonstration
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples
from rbencore_nav.datasets.navitrace.split import (
    parse_id_list,
    read_split,
    scene_holdout,
    split_demos,
    write_split,
)

N = 10  # samples; sample i shows the image of sample 2 * (i // 2): 5 scenes of 2 tasks each


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory):
    """The synthetic sample with two tasks per scene (rows 2k and 2k+1 share row 2k's image and mask)."""
    files = make_navitrace_samples(tmp_path_factory.mktemp("nts"), n=N, seed=4)
    table = pq.read_table(files.parquet)
    rows = table.to_pylist()
    for i, r in enumerate(rows):
        src = rows[2 * (i // 2)]
        r["image"], r["segmentation_mask"] = src["image"], src["segmentation_mask"]
    pq.write_table(table.from_pylist(rows, schema=table.schema), files.parquet)
    return files, rows


def _convert(files, out: Path, *extra: str) -> int:
    parser = argparse.ArgumentParser()
    convert_navitrace.add_arguments(parser)
    return convert_navitrace.run(parser.parse_args(
        ["--parquet", str(files.root), "--out", str(out), "--backend", "precomputed", "--responses",
         str(files.responses), *extra]))


@pytest.fixture(scope="module")
def converted(shared, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("conv") / "nt"
    assert _convert(shared[0], out, "--holdout", "0.4", "--holdout-seed", "3") == 0
    return out


def test_holdout_of_hand_made_scenes_is_grouped_and_seeded() -> None:
    scene_of = {f"s{i}": f"scene{i // 3}" for i in range(12)}  # 4 scenes x 3 samples
    split = scene_holdout(scene_of, 0.25, seed=7)
    assert len(split.test_scenes) == 1 and len(split.test_samples) == 3  # round(0.25 * 4) = 1 scene
    assert {scene_of[s] for s in split.test_samples} == set(split.test_scenes)
    assert not {scene_of[s] for s in split.train_samples} & set(split.test_scenes)
    assert scene_holdout(scene_of, 0.25, seed=7) == split
    picks = {scene_holdout(scene_of, 0.25, seed=s).test_scenes for s in range(20)}
    assert len(picks) > 1  # the seed matters
    assert len(scene_holdout(scene_of, 0.99, seed=0).test_scenes) == 3  # at most n - 1 scenes
    with pytest.raises(ValueError, match="at least 2 scenes"):
        scene_holdout({"a": "x", "b": "x"}, 0.5)


def test_convert_writes_a_split_with_no_scene_on_both_sides(shared, converted: Path) -> None:
    _, rows = shared
    # independent scene ids: the SHA-256 of each row's encoded image bytes
    expect = {r["sample_id"]: hashlib.sha256(r["image"]["bytes"]).hexdigest()[:16] for r in rows}
    split = read_split(converted / "split.json")
    assert split.scene_of == expect and len(set(expect.values())) == N // 2
    train_scenes = {expect[s] for s in split.train_samples}
    test_scenes = {expect[s] for s in split.test_samples}
    assert not train_scenes & test_scenes and set(split.test_samples) | set(split.train_samples) == set(expect)
    assert len(test_scenes) == 2 and len(split.test_samples) == 4  # round(0.4 * 5) scenes of 2 tasks
    raw = json.loads((converted / "split.json").read_text())
    assert raw["test"]["scene_ids"] == sorted(test_scenes) and raw["seed"] == 3 and raw["holdout"] == 0.4
    demos = [Demonstration.from_dict(d) for _, d in iter_jsonl(converted / "demos.jsonl")]
    assert all(d.meta["scene_id"] == expect[d.meta["sample_id"]] for d in demos)
    report = json.loads((converted / "report.json").read_text())
    assert report["holdout"]["test"] == {"n_scenes": 2, "n_samples": 4}
    train, test = split_demos(demos, split)
    assert {d.meta["sample_id"] for d in test} == set(split.test_samples) and len(train) + len(test) == len(demos)


def test_pixel_scene_key_groups_reencoded_copies(shared, tmp_path: Path) -> None:
    files, rows = shared
    img = Image.open(io.BytesIO(rows[0]["image"]["bytes"]))
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=1)  # same pixels, other bytes
    assert buf.getvalue() != rows[0]["image"]["bytes"]
    table = pq.read_table(files.parquet)
    edited = table.to_pylist()
    edited[1]["image"] = {"bytes": buf.getvalue(), "path": None}
    variant = tmp_path / "v"
    (variant / "data").mkdir(parents=True)
    pq.write_table(table.from_pylist(edited, schema=table.schema), variant / "data" / files.parquet.name)
    (variant / "responses.jsonl").write_bytes(files.responses.read_bytes())
    moved = type(files)(variant, variant / "data" / files.parquet.name, {}, variant / "responses.jsonl", N)
    assert _convert(moved, tmp_path / "img", "--holdout", "0.4") == 0
    assert _convert(moved, tmp_path / "px", "--holdout", "0.4", "--scene-key", "pixels") == 0
    by_image = read_split(tmp_path / "img" / "split.json").scene_of
    by_pixels = read_split(tmp_path / "px" / "split.json").scene_of
    sid0, sid1 = rows[0]["sample_id"], rows[1]["sample_id"]
    assert by_image[sid0] != by_image[sid1] and by_pixels[sid0] == by_pixels[sid1]
    assert len(set(by_pixels.values())) == N // 2


def test_bad_split_files_name_the_field(converted: Path, tmp_path: Path) -> None:
    good = json.loads((converted / "split.json").read_text())
    bad = json.loads(json.dumps(good))
    bad["train"]["scene_ids"].append(bad["test"]["scene_ids"][0])
    (tmp_path / "b1.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"b1.json: scenes on both sides \(fields 'train.scene_ids'"):
        read_split(tmp_path / "b1.json")
    bad = json.loads(json.dumps(good))
    bad["train"]["sample_ids"].append(bad["test"]["sample_ids"][0])
    (tmp_path / "b2.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="samples on both sides"):
        read_split(tmp_path / "b2.json")
    (tmp_path / "b3.json").write_text(json.dumps({**good, "format": "other"}))
    with pytest.raises(ValueError, match="b3.json: not a NaviTrace scene split"):
        parse_id_list(str(tmp_path / "b3.json"))
    demo = Demonstration.from_dict(next(iter_jsonl(converted / "demos.jsonl"))[1])
    stray = Demonstration(demo.id, demo.domain, demo.context, demo.action, demo.primitives,
                          {**demo.meta, "sample_id": "elsewhere"})
    with pytest.raises(ValueError, match="belong to no sample of the split"):
        split_demos([stray], read_split(converted / "split.json"))


def test_id_lists_from_a_split(converted: Path, tmp_path: Path) -> None:
    split = read_split(converted / "split.json")
    path = str(converted / "split.json")
    assert parse_id_list(path) == list(split.test_samples)
    assert parse_id_list(path + ":train") == list(split.train_samples)
    assert parse_id_list("a, b") == ["a", "b"]
    copy = write_split(tmp_path / "copy.json", split)
    assert read_split(copy) == split


def test_recipe_and_eval_use_the_split(shared, converted: Path, tmp_path: Path) -> None:
    from rbencore_nav.cli.main import main
    from rbencore_nav.recipe.config import load_config
    from rbencore_nav.recipe.data import prepare_data

    split = read_split(converted / "split.json")
    sets = [f"data.train={converted / 'demos.jsonl'}", f"data.split={converted / 'split.json'}",
            f"data.eval_gt={shared[0].root}"]
    cfg = load_config(Path(__file__).resolve().parents[3] / "configs" / "navitrace.yaml", sets)
    data = prepare_data(cfg, converted)
    assert data.eval_samples == split.test_samples
    assert {d.meta["sample_id"] for d in data.val} == set(split.test_samples)
    assert {d.meta["sample_id"] for d in data.train} == set(split.train_samples)
    assert [t.name for t in data.types] == ["Terrain", "Obstacles", "Affordances", "Plan", "Move", "Social",
                                            "Counterfactuals"]
    with pytest.raises(ValueError, match="are exclusive"):
        prepare_data(load_config(None, ["data.source=jsonl", "data.domain=navigation", *sets,
                                        f"data.val={converted / 'demos.jsonl'}"]), converted)
    pred = shared[0].preds["noisy_gt"]
    n_lines = len(pred.read_text().splitlines())
    assert main(["eval", "--metric", "navitrace", "--nav-pred", str(pred), "--nav-gt", str(shared[0].root),
                 "--sample-ids", str(converted / "split.json"), "--out", str(tmp_path / "ev")]) == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    [report] = summary["results"]
    assert report["inputs"]["sample_ids"] == list(split.test_samples)
    counts = report["counts"]
    assert counts["n_scenarios"] == len(split.test_samples) and counts["n_samples"] == len(data.val)
    assert counts["n_extra"] == n_lines - len(data.val)


def test_predict_keeps_the_held_out_demonstrations(converted: Path, tmp_path: Path, monkeypatch) -> None:
    import rbencore_nav.cli.predict_cmd as predict_cmd
    from rbencore_nav.cli.main import main

    seen = {}  # the demonstrations the prediction step receives (no model is loaded)
    monkeypatch.setattr(predict_cmd, "_predict", lambda args, demos: seen.setdefault("ids", [
        d.meta["sample_id"] for d in demos]) and {"n_samples": len(demos), "n_parse_failed": 0})
    split = read_split(converted / "split.json")
    assert main(["predict", "--run-dir", str(tmp_path), "--demos", str(converted / "demos.jsonl"), "--out",
                 str(tmp_path / "p"), "--sample-ids", str(converted / "split.json")]) == 0
    held = [d["meta"]["sample_id"] for _, d in iter_jsonl(converted / "demos.jsonl")
            if d["meta"]["sample_id"] in split.test_samples]
    assert seen["ids"] == held and sorted(set(held)) == list(split.test_samples)
