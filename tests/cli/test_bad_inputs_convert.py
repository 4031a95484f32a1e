"""Bad-input corpus of ``rbencore-nav convert nuscenes``: malformed records, annotation files, split files, options.

A malformed record is an error (exit 2) naming the file, the token and the field, or with ``--skip-invalid`` a
skipped record counted in ``report.json`` with its token and field (exit 1 past ``--max-invalid-frac``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

EGO = ("*****Ego States:*****\nCurrent State:\n - Velocity (vx,vy): (0.00,4.00)\n"
       "Historical Trajectory (last 2 seconds): [(0.00,-8.00), (0.00,-6.00), (0.00,-4.00), (0.00,-2.00)]\n"
       "Mission Goal: FORWARD\n")
PLAN = "Planned Trajectory:\n[(0.00,2.00), (0.00,4.00), (0.00,6.00), (0.00,8.00), (0.00,10.00), (0.00,12.00)]"
FUT = [[0.0, 0.0]] + [[0.0, 2.0 * i] for i in range(1, 7)]
BOX = {"name": "vehicle.car", "x": 5.0, "y": 10.0, "w": 1.8, "l": 4.5, "yaw": 0.0}


def _rec(token: str = "bad", **over: object) -> dict:
    rec = {"token": token, "ego": EGO, "perception": None, "planning_target": PLAN}
    rec.update(over)
    return {k: v for k, v in rec.items() if v is not ...}


def _boxes(frame0: object) -> list:
    return [frame0] + [[BOX]] * 6


RECORD_ERRORS = [
    ("ego_missing", _rec(ego=...), "ego", "field 'ego' is missing"),
    ("ego_null", _rec(ego=None), "ego", "field 'ego' must be text, got null"),
    ("ego_number", _rec(ego=3), "ego", "field 'ego' must be text, got int"),
    ("ego_list", _rec(ego=[EGO]), "ego", "field 'ego' must be text, got list"),
    ("ego_empty", _rec(ego=""), "ego", "field 'ego' is empty"),
    ("ego_blank", _rec(ego="  \n\t"), "ego", "field 'ego' is empty"),
    ("plan_missing", _rec(planning_target=...), "planning_target", "field 'planning_target' is missing"),
    ("plan_number", _rec(planning_target=6), "planning_target", "field 'planning_target' is not text"),
    ("plan_five_points", _rec(planning_target=PLAN.rsplit(",", 2)[0] + "]"), "planning_target", "expected 6 points"),
    ("plan_garbage", _rec(planning_target="Planned Trajectory:\n[(oops)]"), "planning_target", "not a literal"),
    ("fut_strings", _rec(ego_fut_traj=[["0", "0"]] * 7), "ego_fut_traj", "string '0' where a number"),
    ("fut_bool", _rec(ego_fut_traj=[[False, 0.0]] * 7), "ego_fut_traj", "boolean False"),
    ("fut_shape", _rec(ego_fut_traj=[[0.0, 0.0]] * 5), "ego_fut_traj", "must be finite (7, 2) or (6, 2)"),
    ("fut_disagrees", _rec(ego_fut_traj=[[0.0, 0.0]] * 7), "ego_fut_traj", "disagrees with 'planning_target'"),
    ("mask_two", _rec(ego_fut_mask=[2] * 6), "ego_fut_mask", "must be 0/1"),
    ("mask_string", _rec(ego_fut_mask=["1"] * 6), "ego_fut_mask", "string '1'"),
    ("boxes_six_frames", _rec(gt_boxes=[[BOX]] * 6), "gt_boxes", "must hold 7 frames"),
    ("boxes_missing_key", _rec(gt_boxes=_boxes([{"name": "vehicle.car", "x": 1.0}])), "gt_boxes",
     "expected null or a list of boxes"),
    ("boxes_string_x", _rec(gt_boxes=_boxes([{**BOX, "x": "5.0"}])), "gt_boxes", "frame 0 box 0: string '5.0'"),
    ("boxes_bool_w", _rec(gt_boxes=_boxes([{**BOX, "w": True}])), "gt_boxes", "frame 0 box 0: boolean True"),
    ("boxes_name_number", _rec(gt_boxes=_boxes([{**BOX, "name": 3}])), "gt_boxes", "'name' a string"),
    ("token_null", _rec(token=None), "token", "record 0: field 'token' missing"),
    ("token_number", _rec(token=12), "token", "record 0: field 'token' missing"),
    ("token_empty", _rec(token=""), "token", "record 0: field 'token' missing"),
]


def _annotations(tmp_path: Path, records: list) -> Path:
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(records), encoding="utf-8")
    return path


@pytest.mark.parametrize(("record", "field", "message"), [c[1:] for c in RECORD_ERRORS],
                         ids=[c[0] for c in RECORD_ERRORS])
def test_malformed_record_is_an_error(cli, tmp_path: Path, record: dict, field: str, message: str) -> None:
    ann = _annotations(tmp_path, [record, _rec("good")])
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o")
    assert res.rc == 2, res.err
    *notes, last = res.err.splitlines()  # warnings may come first (e.g. no images); the error is one last line
    assert last.startswith(f"rbencore-nav convert nuscenes: error: {ann}: ") and "error:" not in "".join(notes)
    assert f"field '{field}'" in res.err and message in res.err
    assert ("record 0" if field == "token" else "record 'bad'") in res.err
    assert not (tmp_path / "o" / "demos.jsonl").exists()


@pytest.mark.parametrize(("record", "field", "message"), [c[1:] for c in RECORD_ERRORS],
                         ids=[c[0] for c in RECORD_ERRORS])
def test_malformed_record_is_counted_with_skip_invalid(cli, tmp_path: Path, record: dict, field: str,
                                                       message: str) -> None:
    ann = _annotations(tmp_path, [record, _rec("good")])
    args = ("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o", "--skip-invalid")
    res = cli(*args)
    assert res.rc == 1 and "1 of " in res.err and "--max-invalid-frac" in res.err  # 1 skipped > 5 %
    assert cli(*args, "--max-invalid-frac", "1").rc == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    (item,) = report["skipped"]
    assert item["field"] == field and message in item["reason"] and str(ann) in item["reason"]
    assert report["n_converted"] == 1
    assert [json.loads(x)["id"] for x in (tmp_path / "o" / "demos.jsonl").read_text().splitlines()] == ["good"]


def test_duplicate_token_is_an_error_or_skipped(cli, tmp_path: Path) -> None:
    ann = _annotations(tmp_path, [_rec("good"), _rec("good")])
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o")
    assert res.rc == 2 and f"{ann}: record 1: field 'token' 'good' repeated" in res.err
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o", "--skip-invalid",
              "--max-invalid-frac", "0.4")
    assert res.rc == 1 and "1 of 2 records skipped (50.0% > --max-invalid-frac 40.0%)" in res.err
    assert json.loads((tmp_path / "o" / "report.json").read_text())["n_skipped"] == 1


FILE_ERRORS = [
    ("empty_list", "[]", ["no records (empty annotation list)"]),
    ("bom", b"\xef\xbb\xbf" + json.dumps([_rec("good")]).encode(), ["byte-order mark"]),
    ("binary", b"\x1f\x8b\x08\x00\x00\x00", ["binary data"]),
    ("truncated", json.dumps([_rec("good")])[:40], ["invalid JSON"]),
    ("duplicate_key_list", '[{"token": "a",\n "ego": "x",\n "ego": "y"}]', ["ann.json:3", "duplicate key 'ego'"]),
    ("duplicate_key_concatenated", json.dumps(_rec("a"), indent=1) + '\n{"token": "b",\n"token": "c"}',
     ["record 1", "duplicate key 'token'"]),
    ("top_level_number", "42", ["expected a JSON list of records"]),
    ("list_of_numbers", "[1, 2]", ["expected a JSON list of records"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in FILE_ERRORS], ids=[c[0] for c in FILE_ERRORS])
def test_annotation_file_errors(cli, input_file, tmp_path: Path, content: str | bytes, expect: list[str]) -> None:
    ann = input_file("ann.json", content)
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o")
    assert res.rc == 2, res.err
    assert f"error: {ann}" in res.err and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


SPLIT_ERRORS = [
    ("unknown_split", '{"train": ["good"]}', ["no split 'val'", "train"]),
    ("selects_nothing", '{"val": ["other"]}', ["no record belongs to split 'val'"]),
    ("token_numbers", '{"val": [1, 2]}', ["split 'val': tokens must be non-empty strings, got 1"]),
    ("duplicate_key", '{"val": ["good"],\n "val": []}', ["split.json:2", "duplicate key 'val'"]),
    ("not_an_object", '["good"]', ["expected an object split name -> list of tokens"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in SPLIT_ERRORS], ids=[c[0] for c in SPLIT_ERRORS])
def test_split_file_errors(cli, tmp_path: Path, content: str, expect: list[str]) -> None:
    ann = _annotations(tmp_path, [_rec("good")])
    split = tmp_path / "split.json"
    split.write_text(content)
    res = cli("convert", "nuscenes", "--annotations", ann, "--split-file", split, "--out", tmp_path / "o")
    assert res.rc == 2, res.err
    assert ("split.json" in res.err or str(ann) in res.err) and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


@pytest.mark.parametrize("value", ["-0.1", "1.01", "inf"])
def test_max_invalid_fraction_range(cli, tmp_path: Path, value: str) -> None:
    ann = _annotations(tmp_path, [_rec("good")])
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "o", "--max-invalid-frac", value)
    assert res.rc == 2 and "argument --max-invalid-frac: must be in [0, 1]" in res.err


def test_out_under_a_regular_file(cli, tmp_path: Path) -> None:
    ann = _annotations(tmp_path, [_rec("good")])
    (tmp_path / "file").write_text("x")
    res = cli("convert", "nuscenes", "--annotations", ann, "--out", tmp_path / "file" / "o")
    assert res.rc == 2
    assert f"--out {tmp_path / 'file' / 'o'}: is under the regular file {tmp_path / 'file'}" in res.err


def test_missing_annotation_file(cli, tmp_path: Path) -> None:
    res = cli("convert", "nuscenes", "--annotations", tmp_path / "none.json", "--out", tmp_path / "o")
    assert res.rc == 2 and "No such file or directory" in res.err and str(tmp_path / "none.json") in res.err
