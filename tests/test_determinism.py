"""Determinism of the suite itself: the Hypothesis profile, and the bundled samples against their generator.

* Property tests run derandomized (``tests/conftest.py``, profile ``ci``): the same examples on every run.
* ``scripts/make_samples.py`` regenerated into a temporary folder reproduces ``rbencore_nav/data/samples``
  byte for byte. Binary files whose bytes depend on a third-party encoder version rather than on our generator
  (parquet: the writer records ``created_by`` and its own encodings; JPEG/PNG: Pillow's libjpeg / zlib; npz:
  zlib; pickle: numpy's module paths) are compared decoded when, and only when, their bytes differ; such a
  file is reported in a warning so the samples can be regenerated. Text files (JSON, JSONL) must match byte
  for byte.
"""

from __future__ import annotations

import io
import os
import pickle
import runpy
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "rbencore_nav" / "data" / "samples"
SCRIPT = ROOT / "scripts" / "make_samples.py"
DECODED_OK = (".parquet", ".jpg", ".png", ".npz", ".pkl")


# ------------------------------------------------------------------------------------------------ hypothesis


def test_hypothesis_runs_derandomized_under_the_ci_profile() -> None:
    from hypothesis import given, settings
    from hypothesis import strategies as st

    if os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci":
        pytest.skip(f"HYPOTHESIS_PROFILE={os.environ['HYPOTHESIS_PROFILE']} chosen explicitly")
    s = settings.default
    assert (s.derandomize, s.database, s.deadline, s.max_examples) == (True, None, None, 100)

    seen: list[tuple[int, str]] = []

    @settings(max_examples=25)  # a test's own settings keep the profile's derandomize
    @given(st.integers(), st.text(max_size=6))
    def probe(i: int, t: str) -> None:
        seen.append((i, t))

    probe()
    first = list(seen)
    seen.clear()
    probe()
    assert len(first) == 25 and seen == first  # random draws would differ between the two runs


# ------------------------------------------------------------------------------------------ bundled samples


def _arrays_equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_arrays_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_arrays_equal(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _pixels(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


def _parquet_rows(data: bytes) -> tuple[object, list[dict]]:
    import pyarrow.parquet as pq

    table = pq.read_table(io.BytesIO(data))
    rows = table.to_pylist()
    for r in rows:  # embedded images: compare pixels and path, not the encoder's bytes
        r["image"] = {"pixels": _pixels(r["image"]["bytes"]), "path": r["image"]["path"]}
    return table.schema, rows


def decoded_equal(suffix: str, a: bytes, b: bytes) -> bool:
    """Whether two files of a binary sample format hold the same content (see the module docstring)."""
    if suffix == ".parquet":
        (schema_a, rows_a), (schema_b, rows_b) = _parquet_rows(a), _parquet_rows(b)
        return schema_a.equals(schema_b, check_metadata=True) and _arrays_equal(rows_a, rows_b)
    if suffix in (".jpg", ".png"):
        return _arrays_equal(_pixels(a), _pixels(b))
    if suffix == ".npz":
        with np.load(io.BytesIO(a), allow_pickle=False) as za, np.load(io.BytesIO(b), allow_pickle=False) as zb:
            return za.files == zb.files and all(_arrays_equal(za[k], zb[k]) for k in za.files)
    if suffix == ".pkl":
        return _arrays_equal(pickle.loads(a), pickle.loads(b))  # our own generated files
    raise ValueError(f"no decoded comparison for {suffix!r}: it must match byte for byte")


NOT_GENERATED = {"k_vs_collision.csv"}
"""Shipped sample inputs that scripts/make_samples.py does not write (the fit-scaling example CSV)."""


def _files(root: Path) -> dict[str, Path]:
    return {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).as_posix() not in NOT_GENERATED}


def test_regenerating_the_bundled_samples_reproduces_the_shipped_files(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "samples"
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--out", str(out)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    shipped, made = _files(SHIPPED), _files(out)
    assert list(made) == list(shipped)  # the same file names, none missing, none extra
    # nuscenes: 32 images (24 train + 8 val), 3 annotation / split JSON, 4 metric pickles, 2 bundle files,
    # 2 prediction JSON; navitrace: 1 parquet, 3 prediction JSONL, 1 responses JSONL
    assert len(shipped) == 32 + 3 + 4 + 2 + 2 + 1 + 3 + 1
    byte_diffs, content_diffs = [], []
    for rel, path in shipped.items():
        a, b = path.read_bytes(), made[rel].read_bytes()
        if a == b:
            continue
        byte_diffs.append(rel)
        suffix = Path(rel).suffix
        if suffix not in DECODED_OK or not decoded_equal(suffix, a, b):
            content_diffs.append(rel)
    assert content_diffs == [], f"regenerate with `python scripts/make_samples.py`: {content_diffs}"
    if byte_diffs:
        warnings.warn(f"{len(byte_diffs)} bundled sample file(s) decode identically but differ in bytes "
                      f"(encoder versions): {byte_diffs[:5]}; regenerate with scripts/make_samples.py", stacklevel=1)


def test_decoded_comparison_tells_encodings_from_content(tmp_path: Path) -> None:
    """The fallback comparator itself: a re-encoding is equal, a changed value is not."""
    import pyarrow.parquet as pq

    src = SHIPPED / "navitrace" / "data" / "validation-00000-of-00001.parquet"
    table = pq.read_table(src)
    pq.write_table(table, tmp_path / "plain.parquet", compression="none", row_group_size=2)
    plain = (tmp_path / "plain.parquet").read_bytes()
    assert plain != src.read_bytes() and decoded_equal(".parquet", src.read_bytes(), plain)
    i = table.schema.get_field_index("task")
    changed = table.set_column(i, table.schema.field(i), [table.column(i).to_pylist()[:-1] + ["changed"]])
    changed = changed.replace_schema_metadata(table.schema.metadata)
    assert changed.schema.equals(table.schema, check_metadata=True)  # only the last task string differs
    pq.write_table(changed, tmp_path / "changed.parquet")
    assert not decoded_equal(".parquet", src.read_bytes(), (tmp_path / "changed.parquet").read_bytes())
    seg = SHIPPED / "nuscenes" / "metrics" / "uniad_gt_seg.pkl"
    obj = pickle.loads(seg.read_bytes())
    assert decoded_equal(".pkl", seg.read_bytes(), pickle.dumps(obj, protocol=2))
    first = next(iter(obj))
    obj[first] = obj[first].copy()
    obj[first][0, 0, 0, 0] ^= 1
    assert not decoded_equal(".pkl", seg.read_bytes(), pickle.dumps(obj, protocol=4))
    with pytest.raises(ValueError, match="must match byte for byte"):
        decoded_equal(".json", b"{}", b"{ }")
