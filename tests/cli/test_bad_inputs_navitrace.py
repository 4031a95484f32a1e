"""Bad-input corpus of ``rbencore-nav eval --metric navitrace``: prediction JSONL rows and the parquet GT.

Malformed files and rows without valid ids are errors (exit 2) naming the file, line and field; a well-formed row
whose trace cannot be scored (strings or booleans as coordinates, wrong shape, non-finite or absurd values,
unparseable text) is counted invalid with its reason, as the NaviTrace scorer counts invalid rows.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from rbencore_nav.datasets.navitrace.samples import SampleFiles, make_navitrace_samples

SID, EMB = "synthetic_val_000", "Human"  # the first row of the straight_forward predictions
TRACE = [[0.5, 0.95], [0.5, 0.5]]


@pytest.fixture(scope="module")
def nav(tmp_path_factory: pytest.TempPathFactory) -> SampleFiles:
    return make_navitrace_samples(tmp_path_factory.mktemp("nav"), n=2, seed=0)


def _preds(nav: SampleFiles, path: Path, first: str | bytes) -> Path:
    """The straight_forward predictions with the first line (SID / EMB) replaced by ``first``."""
    lines = nav.preds["straight_forward"].read_text().splitlines()
    assert json.loads(lines[0])["sample_id"] == SID and json.loads(lines[0])["embodiment"] == EMB
    rest = ("\n".join(lines[1:]) + "\n").encode()
    path.write_bytes((first if isinstance(first, bytes) else first.encode()) + b"\n" + rest)
    return path


def _line(**fields: object) -> str:
    return json.dumps({"sample_id": SID, "embodiment": EMB, "trace": TRACE, **fields})


ERRORS = [
    ("invalid_json", '{"sample_id": "synthetic_val_000", "embodiment": ', ["n.jsonl:1", "invalid JSON"]),
    ("duplicate_key", '{"sample_id": "synthetic_val_000", "embodiment": "Human", "trace": null, "trace": [[0, 0]]}',
     ["n.jsonl:1", "duplicate key 'trace'"]),
    ("row_is_list", "[1, 2]", ["n.jsonl:1", "expected a JSON object"]),
    ("no_sample_id", json.dumps({"embodiment": EMB, "trace": TRACE}), ["n.jsonl:1", "needs 'sample_id'"]),
    ("no_embodiment", json.dumps({"sample_id": SID, "trace": TRACE}), ["n.jsonl:1", "'embodiment'"]),
    ("sample_id_number", _line(sample_id=7), ["n.jsonl:1", "field 'sample_id'", "7"]),
    ("sample_id_null", _line(sample_id=None), ["n.jsonl:1", "field 'sample_id'", "None"]),
    ("sample_id_empty", _line(sample_id=""), ["n.jsonl:1", "field 'sample_id'"]),
    ("embodiment_lowercase", _line(embodiment="human"), ["n.jsonl:1", "field 'embodiment'", "'human'"]),
    ("embodiment_null", _line(embodiment=None), ["n.jsonl:1", "field 'embodiment'", "None"]),
    ("embodiment_list", _line(embodiment=["Human"]), ["n.jsonl:1", "field 'embodiment'"]),
    ("text_number", _line(trace=None, text=12), ["n.jsonl:1", "field 'text' must be a string", "12"]),
    ("text_list", _line(trace=None, text=["[[0.5, 0.5]]"]), ["n.jsonl:1", "field 'text'"]),
    ("bom", b"\xef\xbb\xbf" + _line().encode(), ["byte-order mark"]),
    ("binary", b"\x00\x00\x00\x18ftypmp42", ["binary data"]),
    ("not_utf8", _line().encode().replace(b"Human", b"Hum\xe4n"), ["n.jsonl:1", "not UTF-8 text"]),
]


@pytest.mark.parametrize(("first", "expect"), [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS])
def test_navitrace_prediction_errors(cli, nav: SampleFiles, tmp_path: Path, first: str | bytes,
                                     expect: list[str]) -> None:
    pred = _preds(nav, tmp_path / "n.jsonl", first)
    res = cli("eval", "--metric", "navitrace", "--nav-pred", pred, "--nav-gt", nav.root)
    assert res.rc == 2, res.err
    assert res.err.startswith(f"rbencore-nav eval: error: {pred}") and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


def test_duplicate_prediction_row(cli, nav: SampleFiles, tmp_path: Path) -> None:
    pred = _preds(nav, tmp_path / "n.jsonl", _line() + "\n" + _line())
    res = cli("eval", "--metric", "navitrace", "--nav-pred", pred, "--nav-gt", nav.root)
    assert res.rc == 2 and f"{pred}:2: row 2: duplicate prediction for ('{SID}', '{EMB}')" in res.err


COUNTED = [
    ("string_coordinate", _line(trace=[["0.5", 0.9], [0.5, 0.5]]), "string '0.5' where a number is expected"),
    ("bool_coordinate", _line(trace=[[True, 0.9], [0.5, 0.5]]), "boolean True"),
    ("null_coordinate", _line(trace=[[None, 0.9], [0.5, 0.5]]), "null where a number"),
    ("ragged", _line(trace=[[0.5], [0.5, 0.5]]), "ragged"),
    ("flat_list", _line(trace=[1, 2, 3]), "trace must be (n, 2), got (3,)"),
    ("three_columns", _line(trace=[[0.5, 0.5, 0.5]]), "trace must be (n, 2), got (1, 3)"),
    ("empty", _line(trace=[]), "empty trace"),
    ("no_trace", _line(trace=None), "no trace"),
    ("huge", _line(trace=[[1e308, 0.9], [0.5, 0.5]]), "trace point out of range (|x| or |y| > 1e+06 image sizes)"),
    ("beyond_bound", _line(trace=[[0.5, -2e6], [0.5, 0.5]]), "trace point out of range"),
    ("nan", '{"sample_id": "synthetic_val_000", "embodiment": "Human", "trace": [[NaN, 0.9], [0.5, 0.5]]}',
     "non-finite trace point"),
    ("infinity", '{"sample_id": "synthetic_val_000", "embodiment": "Human", "trace": [[0.5, Infinity], [0.5, 0.5]]}',
     "non-finite trace point"),
    ("text_huge", _line(trace=None, text="[[100000000000000000000, 0.95], [0.5, 0.5]]"), "out_of_range"),
    ("text_overflow", _line(trace=None, text="[[" + "9" * 400 + ".0, 0.95], [0.5, 0.5]]"), "non_finite"),
    ("text_unparseable", _line(trace=None, text="I cannot see a path"), "unparseable"),
]


def _nav_result(cli, pred: Path, nav: SampleFiles, out: Path) -> tuple[dict, dict]:
    res = cli("eval", "--metric", "navitrace", "--nav-pred", pred, "--nav-gt", nav.root, "--max-invalid-frac", "1",
              "--out", out)
    assert res.rc == 0, res.err
    report = json.loads((out / "summary.json").read_text())["results"][0]
    with open(out / report["per_sample_csv"], newline="") as fh:
        rows = {(r["sample_id"], r["embodiment"]): r for r in csv.DictReader(fh)}
    return report, rows


@pytest.mark.parametrize(("first", "reason"), [c[1:] for c in COUNTED], ids=[c[0] for c in COUNTED])
def test_navitrace_unscorable_rows_are_counted(cli, nav: SampleFiles, tmp_path: Path, first: str, reason: str) -> None:
    report, rows = _nav_result(cli, _preds(nav, tmp_path / "n.jsonl", first), nav, tmp_path / "o")
    assert report["counts"]["n_invalid"] == 1 and report["counts"]["n_valid"] == report["counts"]["n_samples"] - 1
    row = rows[(SID, EMB)]
    assert row["valid"] == "false" and row["score"] == "" and reason in row["error"]


def test_off_image_point_is_scored_not_dropped(cli, nav: SampleFiles, tmp_path: Path) -> None:
    """A model answering in pixels (values of a few hundred) keeps its (very low) score, as in the reference."""
    report, rows = _nav_result(cli, _preds(nav, tmp_path / "n.jsonl", _line(trace=[[720.0, 900.0], [0.5, 0.5]])),
                               nav, tmp_path / "o")
    assert report["counts"]["n_invalid"] == 0 and rows[(SID, EMB)]["valid"] == "true"
    assert float(rows[(SID, EMB)]["score"]) < -1000.0


# ----------------------------------------------------------------------------------------- parquet GT

def _file(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _half(nav: SampleFiles) -> bytes:
    data = nav.parquet.read_bytes()
    return data[: len(data) // 2]


GT_ERRORS = [
    ("text_as_parquet", lambda nav, d: _file(d / "x.parquet", b"sample_id,task\n"),
     ["x.parquet: not a readable parquet file"]),
    ("empty_parquet", lambda nav, d: _file(d / "x.parquet", b""), ["x.parquet: not a readable parquet file"]),
    ("truncated_parquet", lambda nav, d: _file(d / "x.parquet", _half(nav)), ["x.parquet: not a readable parquet file"]),
    ("json_as_parquet", lambda nav, d: _file(d / "x.parquet", nav.preds["noisy_gt"].read_bytes()),
     ["x.parquet: not a readable parquet file"]),
    ("no_shards", lambda nav, d: _file(d / "data" / "README", b"").parent.parent,
     ["no NaviTrace shards validation-*.parquet"]),
    ("bad_shard_name", lambda nav, d: _file(d / "shard.parquet", nav.parquet.read_bytes()).parent,
     ["shard.parquet: unexpected parquet name"]),
    ("missing_path", lambda nav, d: d / "nowhere", ["nowhere does not exist"]),
]


@pytest.mark.parametrize(("make", "expect"), [c[1:] for c in GT_ERRORS], ids=[c[0] for c in GT_ERRORS])
def test_navitrace_gt_errors(cli, nav: SampleFiles, tmp_path: Path, make, expect: list[str]) -> None:
    gt = make(nav, tmp_path)
    res = cli("eval", "--metric", "navitrace", "--nav-pred", nav.preds["straight_forward"], "--nav-gt", gt)
    assert res.rc == 2, res.err
    assert str(tmp_path) in res.err and res.err.count("\n") == 1 and "Traceback" not in res.err
    for part in expect:
        assert part in res.err


def test_unknown_sample_ids(cli, nav: SampleFiles) -> None:
    res = cli("eval", "--metric", "navitrace", "--nav-pred", nav.preds["straight_forward"], "--nav-gt", nav.root,
              "--sample-ids", "nope")
    assert res.rc == 2 and "sample_ids not in the dataset: ['nope']" in res.err and str(nav.root) in res.err
