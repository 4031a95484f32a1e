"""The NaviTrace benchmark's files: the Hugging Face parquet layout read into frozen :class:`NaviTraceSample` records.

Layout (``leggedrobotics/navitrace``): a folder with ``data/validation-*.parquet`` / ``data/test-*.parquet``
shards, or a single parquet file. Columns: ``sample_id`` str, ``task`` str, ``embodiments`` list<str>, ``image``
struct<bytes, path> (the HF ``Image`` feature), ``segmentation_mask`` list<list<int64>> (H x W Mapillary-Vistas
ids), ``ground_truth`` struct<Bicycle, Human, Legged Robot, Wheeled Robot> (each a list of traces of ``[x, y]``
float64 **pixel** points, or null for the hidden test split), ``category`` list<str>, ``context`` str,
``metadata`` struct. Pixel traces are x = column, y = row, origin top-left, at the image's native resolution.

Read by the NaviTrace evaluation (the GT traces and masks) and by the converter
(:mod:`rbencore_nav.datasets.navitrace.convert`, which turns the samples into demonstrations). Rows are streamed
a few at a time (real rows carry ~1.5 Mpx int64 masks); malformed rows raise naming the file, row and field.

Example:
    >>> for s in iter_navitrace("navitrace/", split="validation"):  # doctest: +SKIP
    ...     s.segmentation_mask.shape == (s.height, s.width)
"""

from __future__ import annotations

import io
import logging
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS

logger = logging.getLogger(__name__)

SPLITS: tuple[str, ...] = ("validation", "test")
COLUMNS: tuple[str, ...] = ("sample_id", "task", "embodiments", "image", "segmentation_mask", "ground_truth",
                            "category", "context", "metadata")
_SHARD_RE = re.compile(r"^(?P<split>[A-Za-z0-9_]+)-\d{5}-of-\d{5}\.parquet$")
_BATCH_ROWS = 4  # rows decoded at once; real rows carry ~1.5 Mpx int64 masks (~12 MB each)


@dataclass(frozen=True, eq=False)
class NaviTraceSample:
    """One NaviTrace scenario.

    Attributes:
        sample_id: Unique id.
        task: Natural-language instruction.
        embodiments: Embodiments scored for this sample (subset of :data:`EMBODIMENTS`).
        image_bytes: The encoded image (PNG/JPEG) exactly as stored.
        width: Image width W in pixels.
        height: Image height H in pixels.
        segmentation_mask: ``(H, W)`` int64 Mapillary-Vistas label ids, indexed ``[row, col]``.
        ground_truth: ``{embodiment: [trace (n, 2) float64 pixels (x, y)], ...}`` or ``None`` where hidden
            (test split). Keys are the struct fields present in the file.
        category: Task categories (one or more).
        context: The dataset's ``context`` string (meaning undocumented upstream).
        metadata: The ``metadata`` struct as a dict (city, country, lighting_conditions, ...).
        split: Split the row came from ("" when unknown).
        source: ``"<file> row <n> (sample ...)"`` provenance.
    """

    sample_id: str
    task: str
    embodiments: tuple[str, ...]
    image_bytes: bytes
    width: int
    height: int
    segmentation_mask: np.ndarray
    ground_truth: Mapping[str, tuple[np.ndarray, ...] | None]
    category: tuple[str, ...] = ()
    context: str = ""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    split: str = ""
    source: str = ""

    def load_image(self) -> Any:
        """Decode the image as an RGB ``PIL.Image`` of size ``(width, height)``."""
        from PIL import Image

        with Image.open(io.BytesIO(self.image_bytes)) as img:
            return img.convert("RGB")

    @property
    def image_format(self) -> str:
        """Lower-case file extension of the encoded image (``"png"``, ``"jpeg"``, ...)."""
        from PIL import Image

        with Image.open(io.BytesIO(self.image_bytes)) as img:
            return (img.format or "png").lower()

    def gt_traces(self, embodiment: str) -> tuple[np.ndarray, ...]:
        """The pixel GT traces of ``embodiment``; raises ``ValueError`` when they are hidden or absent."""
        traces = self.ground_truth.get(embodiment)
        if traces is None:
            raise ValueError(f"sample {self.sample_id!r} ({self.source}): no ground truth for embodiment "
                             f"{embodiment!r} (hidden test split or missing field)")
        if not traces:
            raise ValueError(f"sample {self.sample_id!r} ({self.source}): empty GT list for {embodiment!r}")
        return traces


def navitrace_files(path: str | Path, split: str | None = None) -> list[tuple[Path, str]]:
    """The parquet shards to read, each with its split name.

    Args:
        path: A dataset folder (with ``data/<split>-NNNNN-of-NNNNN.parquet``) or a single parquet file.
        split: Keep only this split; ``None`` keeps every split found (validation first, then test, then others).

    Returns:
        ``[(file, split), ...]`` in reading order.
    """
    path = Path(path)
    if path.is_file():
        m = _SHARD_RE.match(path.name)
        found = m.group("split") if m else ""
        if split is not None and found and found != split:
            raise ValueError(f"{path}: file belongs to split {found!r}, not the requested {split!r}")
        return [(path, found or (split or ""))]
    if not path.is_dir():
        raise FileNotFoundError(f"NaviTrace path {path} does not exist")
    data_dir = path / "data" if (path / "data").is_dir() else path
    shards = []
    for f in sorted(data_dir.glob("*.parquet")):
        m = _SHARD_RE.match(f.name)
        if m is None:
            raise ValueError(f"{f}: unexpected parquet name (want '<split>-NNNNN-of-NNNNN.parquet')")
        shards.append((f, m.group("split")))
    if split is not None:
        shards = [s for s in shards if s[1] == split]
    if not shards:
        want = f"{split}-*.parquet" if split else "*.parquet"
        raise FileNotFoundError(f"no NaviTrace shards {want} under {data_dir}")
    order = {s: i for i, s in enumerate(SPLITS)}
    return sorted(shards, key=lambda s: (order.get(s[1], len(order)), s[1], s[0].name))


def iter_navitrace(path: str | Path, split: str | None = None) -> Iterator[NaviTraceSample]:
    """Stream NaviTrace samples from parquet, a few rows at a time.

    Args:
        path: Dataset folder or single parquet file (see :func:`navitrace_files`).
        split: Split to read (``"validation"``, ``"test"``); ``None`` reads all.

    Yields:
        Validated :class:`NaviTraceSample` records. Bad rows raise ``ValueError`` naming file, row and field.
    """
    for file, split_name in navitrace_files(path, split):
        pf = _open_parquet(file)
        missing = [c for c in COLUMNS if c not in pf.schema_arrow.names]
        if missing:
            raise ValueError(f"{file}: missing columns {missing}; found {pf.schema_arrow.names}")
        row0 = 0
        for batch in _batches(pf, file):
            for i in range(batch.num_rows):
                yield _row_to_sample(batch, i, f"{file} row {row0 + i}", split_name)
            row0 += batch.num_rows


def _open_parquet(file: Path) -> Any:
    """``pq.ParquetFile``; a file that is not parquet (text, truncated) is a ``ValueError`` naming it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(file)
    except (pa.ArrowException, OSError) as exc:
        raise ValueError(f"{file}: not a readable parquet file ({type(exc).__name__}: {exc})") from None


def _batches(pf: Any, file: Path) -> Iterator[Any]:
    """The record batches of ``pf``; corrupt data is a ``ValueError`` naming the file and the first bad row."""
    import pyarrow as pa

    batches = pf.iter_batches(batch_size=_BATCH_ROWS, columns=list(COLUMNS))
    row0 = 0
    while True:
        try:
            batch = next(batches)
        except StopIteration:
            return
        except (pa.ArrowException, OSError) as exc:
            raise ValueError(f"{file}: unreadable parquet data at or after row {row0} "
                             f"({type(exc).__name__}: {exc})") from None
        yield batch
        row0 += batch.num_rows


def _row_to_sample(batch: Any, i: int, where: str, split: str) -> NaviTraceSample:
    col = {name: batch.column(name) for name in COLUMNS}
    sample_id = _req_str(col["sample_id"][i].as_py(), where, "sample_id")
    where = f"{where} (sample {sample_id!r})"
    image = col["image"][i].as_py()
    if not isinstance(image, dict) or not image.get("bytes"):
        raise ValueError(f"{where}: field 'image' has no embedded bytes (got {_short(image)})")
    width, height = _image_size(image["bytes"], where)
    mask = _mask_array(col["segmentation_mask"][i], where)
    if mask.shape != (height, width):
        raise ValueError(f"{where}: field 'segmentation_mask' has shape {mask.shape}, image is "
                         f"(H, W) = {(height, width)}")
    embodiments = tuple(_req_str(e, where, "embodiments") for e in (col["embodiments"][i].as_py() or []))
    _check_embodiments(embodiments, where, "embodiments")
    return NaviTraceSample(
        sample_id=sample_id, task=_req_str(col["task"][i].as_py(), where, "task"), embodiments=embodiments,
        image_bytes=bytes(image["bytes"]), width=width, height=height, segmentation_mask=mask,
        ground_truth=_ground_truth(col["ground_truth"][i].as_py(), where),
        category=tuple(str(c) for c in (col["category"][i].as_py() or [])),
        context=str(col["context"][i].as_py() or ""), metadata=dict(col["metadata"][i].as_py() or {}),
        split=split, source=where)


def _req_str(value: Any, where: str, name: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{where}: field {name!r} must be a string, got {_short(value)}")
    return value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) < 80 else text[:77] + "..."


def _image_size(data: bytes, where: str) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            return int(img.size[0]), int(img.size[1])
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{where}: field 'image' bytes are not a readable image ({exc})") from None


def _mask_array(scalar: Any, where: str) -> np.ndarray:
    """``list<list<int>>`` scalar -> ``(H, W)`` int64 array without a Python-level loop over pixels."""
    import pyarrow as pa
    import pyarrow.compute as pc

    rows = scalar.values
    if rows is None or len(rows) == 0:
        raise ValueError(f"{where}: field 'segmentation_mask' is null or empty")
    if not (pa.types.is_list(rows.type) or pa.types.is_large_list(rows.type)):
        raise ValueError(f"{where}: field 'segmentation_mask' must be list<list<int>>, got list<{rows.type}>")
    if rows.null_count:
        raise ValueError(f"{where}: field 'segmentation_mask' has null rows")
    lengths = pc.list_value_length(rows).to_numpy(zero_copy_only=False)
    if lengths.min() != lengths.max():
        raise ValueError(f"{where}: field 'segmentation_mask' rows have unequal lengths "
                         f"{int(lengths.min())}..{int(lengths.max())}")
    values = rows.flatten()
    if values.null_count or not pa.types.is_integer(values.type):
        raise ValueError(f"{where}: field 'segmentation_mask' must hold non-null integers, got {values.type}")
    arr = values.to_numpy(zero_copy_only=False).astype(np.int64, copy=False)
    arr = arr.reshape(len(rows), int(lengths[0]))
    arr.setflags(write=False)
    return arr


def _check_embodiments(names: Iterable[str], where: str, fieldname: str) -> None:
    bad = [n for n in names if n not in EMBODIMENTS]
    if bad:
        raise ValueError(f"{where}: field {fieldname!r} has unknown embodiments {bad}; valid: {list(EMBODIMENTS)}")


def _ground_truth(value: Any, where: str) -> dict[str, tuple[np.ndarray, ...] | None]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{where}: field 'ground_truth' must be a struct, got {_short(value)}")
    _check_embodiments(value, where, "ground_truth")
    out: dict[str, tuple[np.ndarray, ...] | None] = {}
    for emb, traces in value.items():
        if traces is None:
            out[emb] = None
            continue
        parsed = []
        for j, trace in enumerate(traces):
            arr = np.array(trace if trace is not None else [], dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"{where}: field 'ground_truth.{emb}[{j}]' must be a non-empty finite (n, 2) "
                                 f"list of [x, y] pixels, got shape {arr.shape}")
            arr.setflags(write=False)
            parsed.append(arr)
        out[emb] = tuple(parsed)
    return out


