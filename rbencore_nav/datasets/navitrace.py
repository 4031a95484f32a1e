"""NaviTrace reader: the Hugging Face parquet layout as frozen :class:`NaviTraceSample` records, and demonstrations.

Layout (``leggedrobotics/navitrace``, see ``navitrace-scoring.md`` §1): a folder with
``data/validation-*.parquet`` / ``data/test-*.parquet`` shards, or a single parquet file. Columns:
``sample_id`` str, ``task`` str, ``embodiments`` list<str>, ``image`` struct<bytes, path> (the HF ``Image``
feature), ``segmentation_mask`` list<list<int64>> (H×W Mapillary-Vistas ids), ``ground_truth``
struct<Bicycle, Human, Legged Robot, Wheeled Robot> (each a list of traces of ``[x, y]`` float64 **pixel**
points, or null for the hidden test split), ``category`` list<str>, ``context`` str, ``metadata`` struct.

Frames: pixel traces are x = column, y = row, origin top-left, at the image's native resolution; the
demonstrations' actions are the same traces normalised by ``(W, H)``.

Example:
    >>> for s in iter_navitrace("navitrace/", split="validation"):  # doctest: +SKIP
    ...     s.segmentation_mask.shape == (s.height, s.width)
"""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.datasets.navitrace_split import scene_id
from rbencore_nav.datasets.records import Context, Demonstration
from rbencore_nav.metrics.navitrace import EMBODIMENTS  # the scorer's embodiment names (one definition)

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


def image_filename(sample: NaviTraceSample) -> str:
    """A filesystem-safe image file name for ``sample`` (``<sanitised id>.<ext>``)."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", sample.sample_id)
    ext = {"jpeg": "jpg"}.get(sample.image_format, sample.image_format)
    return f"{safe}.{ext}"


def normalise_trace(trace_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel ``(n, 2)`` (x, y) -> normalised ``(n, 2)`` (x / W, y / H); a new array."""
    arr = np.asarray(trace_px, dtype=np.float64)
    return arr / np.array([float(width), float(height)])


def navitrace_demos(samples: Iterable[NaviTraceSample],
                    primitives_by_key: Mapping[tuple[str, str], Mapping[str, str]] | None = None,
                    *, image_dir: str = "images") -> list[Demonstration]:
    """One navigation demonstration per (sample, embodiment in ``sample.embodiments``).

    Args:
        samples: NaviTrace samples with ground truth (validation split).
        primitives_by_key: ``{(sample_id, embodiment): {primitive name: text}}``; missing keys give no
            primitives.
        image_dir: Folder (relative to the demos file) the converter writes images to; the context image path
            is ``<image_dir>/<image_filename(sample)>``.

    Returns:
        Demonstrations with id ``"<sample_id>|<embodiment>"`` and action = the first GT trace, normalised.
        A sample whose GT for a listed embodiment is hidden raises ``ValueError``.
    """
    prims = primitives_by_key or {}
    demos = []
    for s in samples:
        image = f"{image_dir}/{image_filename(s)}" if image_dir else image_filename(s)
        for emb in s.embodiments:
            traces = s.gt_traces(emb)
            meta = {"sample_id": s.sample_id, "embodiment": emb, "category": list(s.category),
                    "ground_truth_px": [t.tolist() for t in traces], "image_size": [s.width, s.height],
                    "split": s.split, "source": s.source}
            demos.append(Demonstration(
                id=f"{s.sample_id}|{emb}", domain="navigation",
                context=Context(images=(image,), task=s.task, embodiment=emb),
                action=normalise_trace(traces[0], s.width, s.height),
                primitives=dict(prims.get((s.sample_id, emb), {})), meta=meta))
    return demos


def sample_summary(sample: NaviTraceSample) -> dict[str, Any]:
    """A JSON-friendly summary (no image, no mask) for logs and reports."""
    gts = {k: None if v is None else [t.tolist() for t in v] for k, v in sample.ground_truth.items()}
    return json.loads(json.dumps({
        "sample_id": sample.sample_id, "task": sample.task, "embodiments": list(sample.embodiments),
        "width": sample.width, "height": sample.height, "ground_truth": gts, "category": list(sample.category),
        "context": sample.context, "metadata": dict(sample.metadata), "split": sample.split}, default=str))


@dataclass(frozen=True)
class ConvertResult:
    """What :func:`convert_navitrace` wrote.

    Attributes:
        out_dir: Output folder (``images/``, ``demos.jsonl``, ``vqa.jsonl``, ``report.json``).
        n_samples: Samples read.
        n_demos: Demonstrations written.
        n_failed: (sample, embodiment) keys the VQA backend could not answer (left out of demos.jsonl).
        report: The ``report.json`` content.
    """

    out_dir: Path
    n_samples: int
    n_demos: int
    n_failed: int
    report: Mapping[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"out_dir": str(self.out_dir), "n_samples": self.n_samples, "n_demos": self.n_demos,
                "n_failed": self.n_failed}


def _limited(parquet: str | Path, split: str | None, limit: int | None) -> Iterator[NaviTraceSample]:
    import itertools

    return itertools.islice(iter_navitrace(parquet, split), limit)


def _writing_images(samples: Iterable[NaviTraceSample], image_dir: Path) -> Iterator[NaviTraceSample]:
    image_dir.mkdir(parents=True, exist_ok=True)
    for s in samples:
        (image_dir / image_filename(s)).write_bytes(s.image_bytes)
        yield s


def _write_holdout(out: Path, scene_of: Mapping[str, str], holdout: float | None, seed: int, scene_key: str
                   ) -> dict[str, Any] | None:
    """``out/split.json`` for ``holdout`` (None: nothing written, a stale split removed); returns its summary."""
    from rbencore_nav.datasets.navitrace_split import scene_holdout, write_split

    path = out / "split.json"
    if holdout is None:
        path.unlink(missing_ok=True)  # never leave a split of an earlier conversion next to new demos
        return None
    split = scene_holdout(scene_of, holdout, seed, scene_key)
    write_split(path, split)
    logger.info("scene holdout %.2f (seed %d): %s", holdout, seed, split.summary())
    return {"split_file": str(path), **split.summary()}


def convert_navitrace(parquet: str | Path, out_dir: str | Path, backend: Any, *, split: str | None = "validation",
                      cache_dir: str | Path | None = None, limit: int | None = None,
                      primitive_types: Any = None, batch_size: int = 8,
                      config: Mapping[str, Any] | None = None, holdout: float | None = None,
                      holdout_seed: int = 0, scene_key: str = "image") -> ConvertResult:
    """NaviTrace parquet + VQA backend -> ``images/``, ``demos.jsonl``, ``vqa.jsonl``, ``report.json``.

    Two streaming passes over the parquet: VQA (cached in ``cache_dir``, default ``<out>/vqa_cache``), then
    images and demonstrations. The ground truth stays in the parquet; ``report.json["eval"]`` records its path
    and split for scoring. Every demonstration's meta carries its ``scene_id``
    (:func:`rbencore_nav.datasets.navitrace_split.scene_id`); with ``holdout`` a scene-grouped, seeded holdout of
    the samples read is written to ``split.json`` (:mod:`rbencore_nav.datasets.navitrace_split`).

    Args:
        parquet: Dataset folder or parquet file.
        out_dir: Output folder.
        backend: A :class:`rbencore_nav.datasets.vqa.VQABackend`.
        split: Split to read (``None``: all).
        cache_dir: VQA answer cache.
        limit: Read only the first ``limit`` samples.
        primitive_types: xml primitives (default: ``NAVIGATION_PRIMITIVES``).
        batch_size: VQA requests per backend call.
        config: The resolved CLI config, echoed in the report.
        holdout: Fraction of scenes held out for testing (None: no ``split.json``).
        holdout_seed: Seed of the holdout.
        scene_key: How scenes are identified (``"image"`` bytes or decoded ``"pixels"``).
    """
    from rbencore_nav.datasets.records import NAVIGATION_PRIMITIVES, write_jsonl
    from rbencore_nav.datasets.vqa import run_vqa
    from rbencore_nav.provenance import atomic_write_json, env_block

    out = Path(out_dir)
    types = tuple(primitive_types or NAVIGATION_PRIMITIVES)
    vqa = run_vqa(_limited(parquet, split, limit), backend, types, cache_dir or out / "vqa_cache",
                  batch_size=batch_size)
    by_key = {(r.sample_id, r.embodiment): r for r in vqa.results}
    failed = {(s, e) for s, e, _ in vqa.failures}
    demos = []
    scene_of: dict[str, str] = {}
    for s in _writing_images(_limited(parquet, split, limit), out / "images"):
        scene_of[s.sample_id] = scene_id(s, scene_key)
        for d in navitrace_demos([s], vqa.primitives_by_key()):
            key = (d.meta["sample_id"], d.meta["embodiment"])
            if key in failed:
                continue
            parse = by_key[key].parse
            meta = {**d.meta, "scene_id": scene_of[s.sample_id],
                    "vqa": {k: v for k, v in parse.to_dict().items() if k != "texts"}}
            demos.append(Demonstration(d.id, d.domain, d.context, d.action, d.primitives, meta))
    n_samples = len(scene_of)
    holdout_info = _write_holdout(out, scene_of, holdout, holdout_seed, scene_key)
    write_jsonl(out / "demos.jsonl", demos)
    write_jsonl(out / "vqa.jsonl", vqa.results)
    report = {"config": dict(config or {}), "env": env_block(dict(config or {})),
              "parquet": str(Path(parquet).resolve()), "split": split, "n_samples": n_samples,
              "n_demos": len(demos), "primitives": [t.to_dict() for t in types], "vqa": vqa.to_dict(),
              "eval": {"gt_parquet": str(Path(parquet).resolve()), "split": split, "limit": limit,
                       "demo_ids": [d.id for d in demos]}, "holdout": holdout_info}
    atomic_write_json(out / "report.json", report)
    logger.info("wrote %d demos from %d samples to %s (%d VQA failures)", len(demos), n_samples, out, len(failed))
    return ConvertResult(out_dir=out, n_samples=n_samples, n_demos=len(demos), n_failed=len(failed), report=report)
