"""Bad-input corpus of ``rbencore-nav eval`` with planning metrics: predictions (JSON, JSONL, pickle), GT bundles
(npz + bundle.json), reference GT pickles and options.

Every case asserts the exit code and that stderr names the file and the field / token, or, for well-formed but
unscorable rows, that the result counts the row as invalid with its reason (never scored, never a silent 0).
"""

from __future__ import annotations

import csv
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import save_planning_bundle

ZERO = "[[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]]"


def _with_a(first: str, rest: str = "[0, 0], [0, 0], [0, 0], [0, 0], [0, 0]") -> str:
    """A prediction JSON whose token ``a`` has the waypoint text ``first`` then five zero waypoints."""
    return f'{{"a": [{first}, {rest}], "b": {ZERO}}}'


@pytest.fixture(scope="module")
def gt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-token GT bundle (``a``, ``b``; stationary, empty occupancy)."""
    folder = tmp_path_factory.mktemp("gt") / "bundle"
    save_planning_bundle(folder, ["a", "b"], np.zeros((2, 6, 2)), np.ones((2, 6, 2), np.uint8),
                         np.zeros((2, 6, 200, 200), np.uint8), meta={"source": "test"})
    return folder


def _write(path: Path, content: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


# ----------------------------------------------------------------------------------------- prediction JSON

JSON_ERRORS = [
    ("duplicate_key", f'{{"a": {ZERO},\n "a": {ZERO.replace("0]", "9]")},\n "b": {ZERO}}}', ["p.json:2", "duplicate key 'a'"]),
    ("string_number", _with_a('["1.23", 0]'), ["token 'a'", "field 'trajectory'", "string '1.23'"]),
    ("string_word", _with_a('["x", 0]'), ["token 'a'", "field 'trajectory'", "string 'x'"]),
    ("bool_true", _with_a("[true, 0]"), ["token 'a'", "field 'trajectory'", "boolean True"]),
    ("bool_false", _with_a("[0, false]"), ["token 'a'", "field 'trajectory'", "boolean False"]),
    ("null_coordinate", _with_a("[null, 0]"), ["token 'a'", "field 'trajectory'", "null where a number"]),
    ("object_coordinate", _with_a('[{"x": 1}, 0]'), ["token 'a'", "field 'trajectory'", "dict where a number"]),
    ("object_value", f'{{"a": {{"trajectory": {ZERO}}}, "b": {ZERO}}}', ["token 'a'", "field 'trajectory'", "dict"]),
    ("string_value", f'{{"a": "[[0, 0]]", "b": {ZERO}}}', ["token 'a'", "field 'trajectory'", "string"]),
    ("five_waypoints", _with_a("[0, 0]", "[0, 0], [0, 0], [0, 0], [0, 0]"), ["token 'a'", "field 'trajectory'", "got shape (5, 2)"]),
    ("seven_waypoints", _with_a("[0, 0]", "[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]"),
     ["token 'a'", "field 'trajectory'", "12 numbers"]),
    ("three_numbers", _with_a("[0, 0, 0]", "[0, 0, 0], [0, 0, 0], [0, 0, 0]"), ["token 'a'", "field 'trajectory'", "(4, 3)"]),
    ("ragged", _with_a("[0]"), ["token 'a'", "field 'trajectory'", "ragged"]),
    ("empty_list", f'{{"a": [], "b": {ZERO}}}', ["token 'a'", "field 'trajectory'", "(0,)"]),
    ("top_level_list", f"[{ZERO}]", ["expected an object token"]),
    ("top_level_number", "3", ["expected an object token"]),
    ("empty_key", f'{{"": {ZERO}, "a": {ZERO}, "b": {ZERO}}}', ["keys must be non-empty token strings"]),
    ("bom", b"\xef\xbb\xbf" + _with_a("[0, 0]").encode(), ["byte-order mark"]),
    ("binary", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", ["binary data", "NUL byte"]),
    ("latin1", '{"a\xe9": 1}'.encode("latin-1"), ["not UTF-8 text", "0xe9"]),
    ("truncated", _with_a("[0, 0]")[:25], ["invalid JSON"]),
    ("trailing_comma", f'{{"a": {ZERO}, "b": {ZERO},}}', ["invalid JSON"]),
    ("empty_file", "", ["empty file"]),
    ("missing_token", f'{{"a": {ZERO}}}', ["1 of 2 GT tokens have no prediction", "'b'"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in JSON_ERRORS], ids=[c[0] for c in JSON_ERRORS])
def test_prediction_json_errors(cli, gt: Path, tmp_path: Path, content: str | bytes, expect: list[str]) -> None:
    pred = _write(tmp_path / "p.json", content)
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt)
    assert res.rc == 2, res.err
    assert res.err.startswith(f"rbencore-nav eval: error: {pred}") and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err
    assert "Traceback" not in res.err


# A well-formed row that cannot be scored counts as invalid: (value text for token a's first waypoint, reason)
COUNTED = [
    ("huge_1e308", "[1e308, 0]", "waypoint out of range (|x| or |y| > 10000 m)"),
    ("beyond_bound", "[10000.5, 0]", "waypoint out of range"),
    ("negative_beyond", "[0, -1e5]", "waypoint out of range"),
    ("nan", "[NaN, 0]", "non-finite waypoint"),
    ("infinity", "[Infinity, 0]", "non-finite waypoint"),
    ("minus_infinity", "[0, -Infinity]", "non-finite waypoint"),
    ("float_overflow", "[1e400, 0]", "non-finite waypoint"),
    ("int_overflow", "[1" + "0" * 400 + ", 0]", "non-finite waypoint"),
]


def _counted_result(cli, pred: Path, gt: Path, out: Path) -> tuple[dict, dict[str, dict]]:
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt, "--max-invalid-frac", "1", "--out", out)
    assert res.rc == 0, res.err
    report = json.loads((out / "summary.json").read_text())["results"][0]
    with open(out / report["per_sample_csv"], newline="") as fh:
        rows = {r["sample_id"]: r for r in csv.DictReader(fh)}
    return report, rows


@pytest.mark.parametrize(("first", "reason"), [c[1:] for c in COUNTED], ids=[c[0] for c in COUNTED])
def test_prediction_json_unscorable_rows_are_counted(cli, gt: Path, tmp_path: Path, first: str, reason: str) -> None:
    pred = _write(tmp_path / "p.json", _with_a(first))
    report, rows = _counted_result(cli, pred, gt, tmp_path / "o")
    assert (report["counts"]["n_valid"], report["counts"]["n_invalid"]) == (1, 1)
    assert report["summary"]["l2"]["avg"] == 0.0  # only b (exact) is scored: a never enters the mean
    assert rows["a"]["valid"] == "false" and reason in rows["a"]["error"] and rows["b"]["valid"] == "true"


def test_waypoint_at_the_bound_is_scored(cli, gt: Path, tmp_path: Path) -> None:
    pred = _write(tmp_path / "p.json", _with_a("[10000, 0]"))
    report, rows = _counted_result(cli, pred, gt, tmp_path / "o")
    assert report["counts"]["n_invalid"] == 0 and rows["a"]["valid"] == "true"
    assert float(rows["a"]["l2_0.5s"]) == 10000.0  # first step: sqrt(10000^2 + 0^2)


# ----------------------------------------------------------------------------------------- prediction JSONL

def _row(**fields: object) -> str:
    return json.dumps({"token": "b", "trajectory": [[0, 0]] * 6, **fields})


JSONL_ERRORS = [
    ("invalid_json_line", f'{_row(token="a")}\n{{"token": "b",\n', ["p.jsonl:2", "invalid JSON"]),
    ("duplicate_key", '{"token": "a", "trajectory": null, "trajectory": [[0, 0]]}\n' + _row(),
     ["p.jsonl:1", "duplicate key 'trajectory'"]),
    ("row_is_list", f"{_row(token='a')}\n[1, 2]\n", ["p.jsonl:2", "expected a JSON object"]),
    ("no_token", '{"trajectory": null}\n' + _row(), ["p.jsonl:1", "field 'token'"]),
    ("token_number", _row(token=5), ["p.jsonl:1", "field 'token'", "5"]),
    ("token_null", _row(token=None), ["p.jsonl:1", "field 'token'", "None"]),
    ("token_empty", _row(token=""), ["p.jsonl:1", "field 'token'"]),
    ("duplicate_token", f"{_row(token='a')}\n{_row(token='a')}\n", ["p.jsonl:2", "duplicate token 'a'"]),
    ("parse_failed_string", f"{_row(token='a', parse_failed='yes')}\n{_row()}\n",
     ["p.jsonl:1", "token 'a'", "field 'parse_failed'"]),
    ("parse_failed_number", f"{_row(token='a', parse_failed=1)}\n{_row()}\n", ["p.jsonl:1", "field 'parse_failed'"]),
    ("trajectory_missing", '{"token": "a"}\n' + _row(), ["p.jsonl:1", "token 'a'", "field 'trajectory' is missing"]),
    ("string_number", f"{_row(token='a', trajectory=[['0.5', 0]] + [[0, 0]] * 5)}\n{_row()}\n",
     ["p.jsonl:1", "token 'a'", "field 'trajectory'", "string '0.5'"]),
    ("bool_number", f"{_row(token='a', trajectory=[[True, 0]] + [[0, 0]] * 5)}\n{_row()}\n",
     ["p.jsonl:1", "field 'trajectory'", "boolean True"]),
    ("wrong_shape", f"{_row(token='a', trajectory=[[0, 0]] * 4)}\n{_row()}\n", ["p.jsonl:1", "field 'trajectory'"]),
    ("bom", b"\xef\xbb\xbf" + f"{_row(token='a')}\n{_row()}\n".encode(), ["byte-order mark"]),
    ("binary", b"\x00\x01\x02", ["binary data"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in JSONL_ERRORS], ids=[c[0] for c in JSONL_ERRORS])
def test_prediction_jsonl_errors(cli, gt: Path, tmp_path: Path, content: str | bytes, expect: list[str]) -> None:
    pred = _write(tmp_path / "p.jsonl", content)
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt)
    assert res.rc == 2, res.err
    assert str(pred) in res.err and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


JSONL_COUNTED = [
    ("parse_failed", _row(token="a", trajectory=None, parse_failed=True, error="no list"), "parse_failed: no list"),
    ("null_trajectory", _row(token="a", trajectory=None), "no trajectory (null)"),
    ("nan", '{"token": "a", "trajectory": [[NaN, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]]}', "non-finite"),
    ("huge", _row(token="a", trajectory=[[0, 1e308]] + [[0, 0]] * 5), "out of range"),
]


@pytest.mark.parametrize(("line", "reason"), [c[1:] for c in JSONL_COUNTED], ids=[c[0] for c in JSONL_COUNTED])
def test_prediction_jsonl_unscorable_rows_are_counted(cli, gt: Path, tmp_path: Path, line: str, reason: str) -> None:
    pred = _write(tmp_path / "p.jsonl", f"{line}\n\n{_row()}\n")  # the blank line is skipped, not a row
    report, rows = _counted_result(cli, pred, gt, tmp_path / "o")
    assert (report["counts"]["n_valid"], report["counts"]["n_invalid"]) == (1, 1)
    assert rows["a"]["valid"] == "false" and reason in rows["a"]["error"]


# ----------------------------------------------------------------------------------------- prediction pickle

def _pickle(obj: object) -> bytes:
    return pickle.dumps(obj)


GOOD = np.zeros((6, 2))
PICKLE_ERRORS = [
    ("truncated", _pickle({"a": GOOD, "b": GOOD})[:-20], ["not a readable pickle", "truncated"]),
    ("garbage", b"\x80\x05garbage bytes", ["not a readable pickle"]),
    ("text", b"just some text\n", ["not a readable pickle"]),
    ("empty", b"", ["not a readable pickle", "EOFError"]),
    ("list", _pickle([GOOD, GOOD]), ["expected a dict token -> array"]),
    ("string_array", _pickle({"a": np.full((6, 2), "1.0"), "b": GOOD}), ["token 'a'", "field 'trajectory'", "dtype <U3"]),
    ("bool_array", _pickle({"a": np.zeros((6, 2), bool), "b": GOOD}), ["token 'a'", "field 'trajectory'", "dtype bool"]),
    ("object_with_string", _pickle({"a": np.array([["1", 0.0]] * 6, dtype=object), "b": GOOD}),
     ["token 'a'", "field 'trajectory'", "string '1'"]),
    ("int_keys", _pickle({1: GOOD, 2: GOOD}), ["keys must be non-empty token strings", "1"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in PICKLE_ERRORS], ids=[c[0] for c in PICKLE_ERRORS])
def test_prediction_pickle_errors(cli, gt: Path, tmp_path: Path, content: bytes, expect: list[str]) -> None:
    pred = _write(tmp_path / "p.pkl", content)
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt, "--allow-pickle")
    assert res.rc == 2, res.err
    assert res.err.startswith(f"rbencore-nav eval: error: {pred}") and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


def test_pickle_without_allow_pickle_is_refused(cli, gt: Path, tmp_path: Path) -> None:
    pred = _write(tmp_path / "p.pkl", _pickle({"a": GOOD, "b": GOOD}))
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt)
    assert res.rc == 2 and f"{pred} is a pickle; unpickling can execute arbitrary code" in res.err


@pytest.mark.parametrize(("value", "reason"), [(np.full((6, 2), np.nan), "non-finite waypoint"),
                                               (np.full((6, 2), 1e308), "waypoint out of range")],
                         ids=["nan", "huge"])
def test_prediction_pickle_unscorable_rows_are_counted(cli, gt: Path, tmp_path: Path, value: np.ndarray,
                                                       reason: str) -> None:
    pred = _write(tmp_path / "p.pkl", _pickle({"a": value, "b": GOOD}))
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt, "--allow-pickle", "--max-invalid-frac", "1",
              "--out", tmp_path / "o")
    assert res.rc == 0, res.err
    report = json.loads((tmp_path / "o" / "summary.json").read_text())["results"][0]
    assert report["counts"]["n_invalid"] == 1
    assert reason in (tmp_path / "o" / report["per_sample_csv"]).read_text()


# ----------------------------------------------------------------------------------------- other inputs

def test_unknown_suffix_and_missing_file(cli, gt: Path, tmp_path: Path) -> None:
    pred = _write(tmp_path / "p.txt", "{}")
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt)
    assert res.rc == 2 and f"{pred}: unknown prediction format '.txt'" in res.err
    res = cli("eval", "--metric", "uniad", "--pred", tmp_path / "nope.json", "--gt", gt)
    assert res.rc == 2 and f"{tmp_path / 'nope.json'}: prediction file not found" in res.err


def test_duplicate_prediction_names(cli, gt: Path, tmp_path: Path) -> None:
    pred = _write(tmp_path / "p.json", _with_a("[0, 0]"))
    res = cli("eval", "--metric", "uniad", "--pred", f"x={pred}", "--pred", f"x={pred}", "--gt", gt)
    assert res.rc == 2 and "prediction names ['x'] are used twice" in res.err


@pytest.mark.parametrize(("value", "message"), [("-1", "must be in [0, 1], got -1"), ("1.5", "must be in [0, 1]"),
                                                ("nan", "must be in [0, 1]"), ("abc", "expected a number in [0, 1]")])
def test_max_invalid_frac_out_of_range(cli, gt: Path, tmp_path: Path, value: str, message: str) -> None:
    pred = _write(tmp_path / "p.json", _with_a("[0, 0]"))
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", gt, "--max-invalid-frac", value)
    assert res.rc == 2 and "argument --max-invalid-frac" in res.err and message in res.err
