"""Generated and converted data folders are reused by the one cache rule (their stamp's content hash)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rbencore_nav.core.provenance import identity_record
from rbencore_nav.recipe.config import load_config
from rbencore_nav.recipe.data import CACHE_FILE, cached_folder, prepare_data

REPO = Path(__file__).resolve().parents[2]


def test_cached_folder_builds_once_and_rebuilds_when_the_identity_changes(tmp_path: Path) -> None:
    built: list[int] = []

    def build(n: int) -> None:
        (tmp_path / "out").mkdir(exist_ok=True)
        (tmp_path / "out" / "demos.jsonl").write_text(f"{n}\n")
        built.append(n)

    out = tmp_path / "out"
    assert cached_folder(out, {"episodes": 2}, lambda: build(1), "data") == (False, None)
    assert cached_folder(out, {"episodes": 2}, lambda: build(2), "data") == (True, None)
    assert built == [1] and (out / "demos.jsonl").read_text() == "1\n"
    assert cached_folder(out, {"episodes": 3}, lambda: build(3) or "made", "data") == (False, "made")
    assert built == [1, 3] and json.loads((out / CACHE_FILE).read_text()) == identity_record({"episodes": 3})


def test_a_failed_build_leaves_no_valid_stamp(tmp_path: Path) -> None:
    out = tmp_path / "out"
    cached_folder(out, {"v": 1}, lambda: out.mkdir(), "data")

    def fail() -> None:
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        cached_folder(out, {"v": 2}, fail, "data")
    assert not (out / CACHE_FILE).exists()  # neither identity is claimed by the half-written folder
    assert cached_folder(out, {"v": 1}, lambda: None, "data") == (False, None)


def test_the_converted_nuscenes_sample_is_reused_by_its_input_digests(tmp_path: Path) -> None:
    cfg = load_config(REPO / "configs" / "tiny_driving.yaml", ["data.max_train=2", "data.max_val=2"])
    first = prepare_data(cfg, tmp_path)
    demos = tmp_path / "data" / "nuscenes_val" / "demos.jsonl"
    stamp = json.loads((demos.parent / CACHE_FILE).read_text())
    assert stamp["config"]["source"] == "nuscenes-sample" and stamp["config"]["split"] == "val"
    assert set(stamp["config"]) == {"source", "split", "annotations", "split_file", "images"}
    demos.write_text(demos.read_text())  # touched, same content: still reused (no file times involved)
    mtime = demos.stat().st_mtime_ns
    again = prepare_data(cfg, tmp_path)
    assert again == first and demos.stat().st_mtime_ns == mtime
    # a stamp from other inputs (e.g. an older bundled sample) makes the folder convert again
    stale = {**stamp["config"], "annotations": "0" * 16}
    (demos.parent / CACHE_FILE).write_text(json.dumps(identity_record(stale)))
    demos.write_text("")
    assert prepare_data(cfg, tmp_path) == first and demos.read_text()


def test_generated_highway_data_in_memory_equals_the_cached_files(tmp_path: Path) -> None:
    from rbencore_nav.recipe.stages import data_digest

    over = ["data.highway_episodes=2", "data.highway_steps=3", "data.highway_dev_fraction=0.5"]
    cfg = load_config(REPO / "configs" / "tiny_highway.yaml", over)
    made = prepare_data(cfg, tmp_path)  # generated: the demonstrations come from memory
    assert made.train and made.val
    stamp = tmp_path / "data" / "highway" / CACHE_FILE
    assert json.loads(stamp.read_text())["config"]["n_episodes"] == 2
    read = prepare_data(cfg, tmp_path)  # reused: read back from the files
    assert read == made and data_digest(read) == data_digest(made)
    assert [json.dumps(d.to_dict(), sort_keys=True) for d in read.val] == \
        [json.dumps(d.to_dict(), sort_keys=True) for d in made.val]
    assert all(Path(p).is_absolute() and Path(p).is_file() for d in made.train for p in d.context.images)
