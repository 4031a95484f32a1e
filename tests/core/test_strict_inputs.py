"""Unit tests of the strict loading helpers: JSON reading, real numbers, staged output folders, umask modes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.core.numbers import out_of_range, real_array
from rbencore_nav.core.provenance import atomic_write_json, atomic_write_text, umask_mode
from rbencore_nav.core.staging import StagedOutputs, check_output_dir
from rbencore_nav.core.strict_json import iter_jsonl, line_of_duplicate, load_json, loads


def test_duplicate_keys_name_the_line() -> None:
    text = '{"a": 1,\n "b": {"c": 2,\n  "c": 3}}'
    with pytest.raises(ValueError, match=r"^f\.json:3: duplicate key 'c'"):
        loads(text, "f.json")
    assert line_of_duplicate(text, "c") == 3 and line_of_duplicate(text, "a") is None


def test_nan_literals_parse_but_objects_must_be_unique(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text('{"x": [NaN, Infinity]}')
    value = load_json(tmp_path / "a.json")["x"]
    assert np.isnan(value[0]) and value[1] == float("inf")
    (tmp_path / "b.jsonl").write_text('{"k": 1}\n\n{"k": 2, "k": 3}\n')
    rows = iter_jsonl(tmp_path / "b.jsonl")
    assert next(rows) == (1, {"k": 1})
    with pytest.raises(ValueError, match=r"b\.jsonl:3: duplicate key 'k'"):
        next(rows)


@pytest.mark.parametrize(("value", "expected"), [
    ([[1, 2.5], [3, 4]], [[1.0, 2.5], [3.0, 4.0]]),
    (np.arange(4, dtype=np.int32).reshape(2, 2), [[0.0, 1.0], [2.0, 3.0]]),
    (np.array([[1.0, None]], dtype=object)[:, :1], [[1.0]]),
    (7, 7.0),
    ([10 ** 400, -(10 ** 400)], [float("inf"), float("-inf")]),
])
def test_real_array_accepts_real_numbers(value, expected) -> None:
    np.testing.assert_array_equal(real_array(value), np.asarray(expected, dtype=np.float64))


@pytest.mark.parametrize(("value", "match"), [
    ([["1.0", 2]], r"string '1\.0' where a number is expected"),
    ([[True, 2]], r"boolean True"),
    (np.array([True]), r"dtype bool"),
    (np.array(["1"]), r"dtype <U1"),
    ([[1, None]], r"null where a number"),
    ([[1, 2], [3]], r"ragged"),
    ({"x": 1}, r"dict where a number"),
])
def test_real_array_rejects_coercions(value, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        real_array(value)
    assert real_array([True, False], allow_bool=True).tolist() == [1.0, 0.0]


def test_out_of_range_ignores_non_finite_values() -> None:
    assert out_of_range(np.array([1e4, -1e4, np.nan]), 1e4) is False
    assert out_of_range(np.array([1e4 + 1e-9]), 1e4) is True
    assert out_of_range(np.array([]), 1.0) is False


def test_staged_outputs_commit_and_discard(tmp_path: Path) -> None:
    dest = tmp_path / "new" / "out"
    with StagedOutputs(dest) as stage:
        stage.write_text("a.txt", "A")
        assert not dest.exists()  # nothing visible before commit
    assert not dest.exists() and list(tmp_path.iterdir()) == []  # discarded: staging folder removed
    with StagedOutputs(dest) as stage:
        stage.write_text("a.txt", "A")
        stage.write_text("b.txt", "B")
        assert stage.commit() == [dest / "a.txt", dest / "b.txt"]
    assert (dest / "a.txt").read_text() == "A" and sorted(p.name for p in dest.iterdir()) == ["a.txt", "b.txt"]
    with StagedOutputs(dest) as stage, pytest.raises(ValueError, match="not a plain, new file name"):
        stage.write_text("../x.txt", "x")


def test_check_output_dir(tmp_path: Path) -> None:
    assert check_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match=r"--plot .*/f/g: is under the regular file .*/f, not a folder"):
        check_output_dir(tmp_path / "f" / "g", "--plot")


def test_atomic_writes_use_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        assert umask_mode() == 0o640
        text = atomic_write_text(tmp_path / "t.txt", "x")
        js = atomic_write_json(tmp_path / "j.json", {"v": 1})
    finally:
        os.umask(old)
    assert text.stat().st_mode & 0o777 == 0o640 and js.stat().st_mode & 0o777 == 0o640
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        atomic_write_json(tmp_path / "n.json", {"v": float("nan")}, allow_nan=False)
    assert not (tmp_path / "n.json").exists()
