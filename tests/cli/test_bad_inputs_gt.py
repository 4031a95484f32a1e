"""Bad-input corpus of ``rbencore-nav eval`` planning GT: our bundle (npz + bundle.json) and the reference pickles.

GT is data, not a prediction: every defect is an error (exit 2) naming the file and the field or token.
"""

from __future__ import annotations

import io
import json
import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import save_planning_bundle

PRED = {"a": [[0.0, 0.0]] * 6, "b": [[0.0, 0.0]] * 6}


def _arrays(**over: object) -> dict[str, object]:
    arrays: dict[str, object] = {"tokens": np.array(["a", "b"]), "traj": np.zeros((2, 6, 2)),
                                 "mask": np.ones((2, 6, 2), np.uint8), "occ": np.zeros((2, 6, 200, 200), np.uint8)}
    arrays.update(over)
    return {k: v for k, v in arrays.items() if v is not None}


def _npz_bytes(arrays: dict[str, object]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _good_bundle(folder: Path) -> None:
    save_planning_bundle(folder, ["a", "b"], np.zeros((2, 6, 2)), np.ones((2, 6, 2), np.uint8),
                         np.zeros((2, 6, 200, 200), np.uint8), meta={"source": "test"})


def _npz_case(content: bytes) -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        _good_bundle(folder)
        (folder / "planning_gt.npz").write_bytes(content)
        return folder / "planning_gt.npz"
    return make


def _json_case(text: str | bytes) -> Callable[[Path], Path]:
    def make(folder: Path) -> Path:
        _good_bundle(folder)
        path = folder / "bundle.json"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return path
    return make


GOOD_NPZ = _npz_bytes(_arrays())
BUNDLE_ERRORS = [
    ("npz_garbage", _npz_case(b"PK\x03\x04 not really a zip"), ["not a readable planning GT npz"]),
    ("npz_truncated", _npz_case(GOOD_NPZ[: len(GOOD_NPZ) // 2]), ["not a readable planning GT npz"]),
    ("npz_text", _npz_case(b"tokens,traj\n"), ["not a readable planning GT npz"]),
    ("npz_empty", _npz_case(b""), ["not a readable planning GT npz"]),
    ("npz_missing_occ", _npz_case(_npz_bytes(_arrays(occ=None))), ["missing arrays ['occ']"]),
    ("npz_numeric_tokens", _npz_case(_npz_bytes(_arrays(tokens=np.array([1, 2])))), ["field 'tokens'"]),
    ("npz_pickled_tokens", _npz_case(_npz_bytes(_arrays(tokens=np.array(["a", 2], dtype=object)))),
     ["not a readable planning GT npz", "allow_pickle"]),
    ("npz_traj_nan", _npz_case(_npz_bytes(_arrays(traj=np.full((2, 6, 2), np.nan)))), ["field 'traj' must be finite"]),
    ("npz_traj_huge", _npz_case(_npz_bytes(_arrays(traj=np.full((2, 6, 2), 1e5)))), ["field 'traj' has values beyond"]),
    ("npz_traj_shape", _npz_case(_npz_bytes(_arrays(traj=np.zeros((2, 7, 2))))), ["field 'traj' must have shape"]),
    ("npz_traj_int", _npz_case(_npz_bytes(_arrays(traj=np.zeros((2, 6, 2), np.int64)))), ["field 'traj'", "float64"]),
    ("npz_mask_two", _npz_case(_npz_bytes(_arrays(mask=np.full((2, 6, 2), 2, np.uint8)))), ["field 'mask'"]),
    ("npz_occ_float", _npz_case(_npz_bytes(_arrays(occ=np.zeros((2, 6, 200, 200))))), ["field 'occ' must be uint8"]),
    ("npz_duplicate_tokens", _npz_case(_npz_bytes(_arrays(tokens=np.array(["a", "a"])))), ["duplicate tokens ['a']"]),
    ("json_invalid", _json_case('{"format": "rbencore-planning-gt",'), ["bundle.json", "invalid JSON"]),
    ("json_format", _json_case('{"format": "other", "version": 1}'), ["field 'format'/'version'", "'other'"]),
    ("json_version_string", _json_case('{"format": "rbencore-planning-gt", "version": "1"}'),
     ["field 'format'/'version'", "'1'"]),
    ("json_version_bool", _json_case('{"format": "rbencore-planning-gt", "version": true}'), ["field 'format'/'version'"]),
    ("json_version_newer", _json_case('{"format": "rbencore-planning-gt", "version": 99}'), ["v99"]),
    ("json_duplicate_key", _json_case('{"format": "rbencore-planning-gt",\n "version": 1,\n "version": 0}'),
     ["bundle.json:3", "duplicate key 'version'"]),
    ("json_bom", _json_case(b'\xef\xbb\xbf{"format": "rbencore-planning-gt", "version": 1}'), ["byte-order mark"]),
    ("json_list", _json_case("[1]"), ["expected a JSON object"]),
]


@pytest.mark.parametrize(("make", "expect"), [c[1:] for c in BUNDLE_ERRORS], ids=[c[0] for c in BUNDLE_ERRORS])
def test_gt_bundle_errors(cli, tmp_path: Path, make: Callable[[Path], Path], expect: list[str]) -> None:
    bad = make(tmp_path / "gt")
    (tmp_path / "p.json").write_text(json.dumps(PRED))
    res = cli("eval", "--metric", "uniad", "--pred", tmp_path / "p.json", "--gt", tmp_path / "gt")
    assert res.rc == 2, res.err
    assert str(bad) in res.err and res.err.count("\n") == 1 and "Traceback" not in res.err
    for part in expect:
        assert part in res.err


def test_gt_folder_without_gt(cli, tmp_path: Path) -> None:
    (tmp_path / "gt").mkdir()
    (tmp_path / "p.json").write_text(json.dumps(PRED))
    res = cli("eval", "--metric", "uniad", "--pred", tmp_path / "p.json", "--gt", tmp_path / "gt")
    assert res.rc == 2 and f"{tmp_path / 'gt'}: no planning GT found" in res.err


# ----------------------------------------------------------------------------------------- reference pickles

def _reference(folder: Path, **over: object) -> None:
    """Agent-Driver layout for tokens a, b; ``over`` replaces a file's dict (bytes = raw file content)."""
    files: dict[str, object] = {"gt_traj.pkl": {t: np.zeros((1, 7, 2)) for t in "ab"},
                                "gt_traj_mask.pkl": {t: np.ones(12) for t in "ab"},
                                "uniad_gt_seg.pkl": {t: np.zeros((1, 7, 200, 200), np.uint8) for t in "ab"}}
    files.update(over)
    folder.mkdir(parents=True, exist_ok=True)
    for name, obj in files.items():
        if obj is not None:
            (folder / name).write_bytes(obj if isinstance(obj, bytes) else pickle.dumps(obj))


def _traj(a: object) -> dict[str, object]:
    return {"a": a, "b": np.zeros((6, 2))}


REFERENCE_ERRORS = [
    ("traj_truncated", {"gt_traj.pkl": pickle.dumps(_traj(np.zeros((6, 2))))[:-9]}, "gt_traj.pkl",
     ["not a readable pickle"]),
    ("traj_strings", {"gt_traj.pkl": _traj(np.full((6, 2), "0"))}, "gt_traj.pkl", ["token 'a'", "field 'gt_traj'"]),
    ("traj_nan", {"gt_traj.pkl": _traj(np.full((6, 2), np.nan))}, "gt_traj.pkl",
     ["token 'a'", "field 'gt_traj' has non-finite"]),
    ("traj_nan_after_current_step", {"gt_traj.pkl": _traj(np.vstack([np.zeros((1, 2)), np.full((6, 2), np.nan)]))},
     "gt_traj.pkl", ["token 'a'", "field 'gt_traj' has non-finite"]),
    ("traj_huge", {"gt_traj.pkl": _traj(np.full((6, 2), 2e4))}, "gt_traj.pkl", ["token 'a'", "beyond"]),
    ("traj_shape", {"gt_traj.pkl": _traj(np.zeros((5, 2)))}, "gt_traj.pkl", ["token 'a'", "field 'gt_traj' must be"]),
    ("traj_int_keys", {"gt_traj.pkl": {1: np.zeros((6, 2))}}, "gt_traj.pkl", ["keys must be non-empty token strings"]),
    ("mask_half", {"gt_traj_mask.pkl": {"a": np.full(12, 0.5), "b": np.ones(12)}}, "gt_traj_mask.pkl",
     ["token 'a'", "field 'gt_traj_mask'"]),
    ("mask_strings", {"gt_traj_mask.pkl": {"a": np.full(12, "1"), "b": np.ones(12)}}, "gt_traj_mask.pkl",
     ["token 'a'", "field 'gt_traj_mask'"]),
    ("mask_missing_token", {"gt_traj_mask.pkl": {"a": np.ones(12)}}, "gt_traj_mask.pkl",
     ["token 'b' from gt_traj.pkl is missing"]),
    ("seg_shape", {"uniad_gt_seg.pkl": {t: np.zeros((1, 7, 100, 100), np.uint8) for t in "ab"}}, "uniad_gt_seg.pkl",
     ["token 'a'", "occupancy must be"]),
    ("seg_missing", {"uniad_gt_seg.pkl": None}, "gt", ["none of ['uniad_gt_seg.pkl'"]),
    ("seg_garbage", {"uniad_gt_seg.pkl": b"garbage"}, "uniad_gt_seg.pkl", ["not a readable pickle"]),
]


@pytest.mark.parametrize(("over", "name", "expect"), [c[1:] for c in REFERENCE_ERRORS],
                         ids=[c[0] for c in REFERENCE_ERRORS])
def test_reference_gt_errors(cli, tmp_path: Path, over: dict, name: str, expect: list[str]) -> None:
    _reference(tmp_path / "gt", **over)
    (tmp_path / "p.json").write_text(json.dumps(PRED))
    res = cli("eval", "--metric", "uniad", "--pred", tmp_path / "p.json", "--gt", tmp_path / "gt", "--allow-pickle")
    assert res.rc == 2, res.err
    assert str(tmp_path / "gt" / name if name != "gt" else tmp_path / "gt") in res.err and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err


def test_reference_gt_needs_allow_pickle(cli, tmp_path: Path) -> None:
    _reference(tmp_path / "gt")
    (tmp_path / "p.json").write_text(json.dumps(PRED))
    res = cli("eval", "--metric", "uniad", "--pred", tmp_path / "p.json", "--gt", tmp_path / "gt")
    assert res.rc == 2 and f"{tmp_path / 'gt'}/gt_traj.pkl is a pickle" in res.err
    ok = cli("eval", "--metric", "uniad", "--pred", tmp_path / "p.json", "--gt", tmp_path / "gt", "--allow-pickle")
    assert ok.rc == 0 and "gt_traj.pkl: dropped the leading current step of 2 token(s)" in ok.out
