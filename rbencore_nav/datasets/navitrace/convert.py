"""NaviTrace samples (:mod:`rbencore_nav.evaluation.navitrace_parquet`) -> navigation demonstrations with VQA
primitives, images and an optional scene-grouped holdout.

Frames: the benchmark's pixel traces (x = column, y = row, origin top-left) become the demonstrations' actions
normalised by ``(W, H)``.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.paths import FileNameRegistry, safe_file_name
from rbencore_nav.core.records import Context, Demonstration
from rbencore_nav.datasets.navitrace.split import scene_id
from rbencore_nav.evaluation.navitrace_parquet import NaviTraceSample, iter_navitrace

logger = logging.getLogger(__name__)

_UNSAFE_EXT = re.compile(r"[^A-Za-z0-9]")

def image_filename(sample: NaviTraceSample) -> str:
    """The image file name of ``sample``: ``<sanitised id>-<hash>.<ext>`` (:func:`safe_file_name`, one-to-one)."""
    ext = {"jpeg": "jpg"}.get(sample.image_format, sample.image_format)
    return safe_file_name(sample.sample_id, f".{_UNSAFE_EXT.sub('_', ext)}")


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
        """JSON-serialisable counts and the output folder."""
        return {"out_dir": str(self.out_dir), "n_samples": self.n_samples, "n_demos": self.n_demos,
                "n_failed": self.n_failed}


def _limited(parquet: str | Path, split: str | None, limit: int | None) -> Iterator[NaviTraceSample]:
    import itertools

    return itertools.islice(iter_navitrace(parquet, split), limit)


def _writing_images(samples: Iterable[NaviTraceSample], image_dir: Path) -> Iterator[NaviTraceSample]:
    image_dir.mkdir(parents=True, exist_ok=True)
    names = FileNameRegistry()
    for s in samples:
        (image_dir / names.claim(image_filename(s), s.sample_id)).write_bytes(s.image_bytes)
        yield s


def _write_holdout(out: Path, scene_of: Mapping[str, str], holdout: float | None, seed: int, scene_key: str
                   ) -> dict[str, Any] | None:
    """``out/split.json`` for ``holdout`` (None: nothing written, a stale split removed); returns its summary."""
    from rbencore_nav.datasets.navitrace.split import scene_holdout, write_split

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
    (:func:`rbencore_nav.datasets.navitrace.split.scene_id`); with ``holdout`` a scene-grouped, seeded holdout of
    the samples read is written to ``split.json`` (:mod:`rbencore_nav.datasets.navitrace.split`).

    Args:
        parquet: Dataset folder or parquet file.
        out_dir: Output folder.
        backend: A :class:`rbencore_nav.vqa.runs.VQABackend`.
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
    from rbencore_nav.core.provenance import atomic_write_json, env_block
    from rbencore_nav.core.records import NAVIGATION_PRIMITIVES, write_jsonl
    from rbencore_nav.vqa.runs import run_vqa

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
