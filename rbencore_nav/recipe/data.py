"""Where a recipe's demonstrations come from: generated highway-env data, the bundled nuScenes-format sample,
the bundled NaviTrace sample, or user JSONL files (``rbencore-nav convert ...`` output).

Generated and converted sources are cached under ``<root>/data/<name>/``; a folder is reused when its stamp
(:data:`CACHE_FILE`) holds the content hash of the current inputs' identity (the generator's settings and version,
or the digests of the bundled input files), the one rule of :func:`rbencore_nav.core.provenance.check_cache`."""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav.core.locks import folder_lock
from rbencore_nav.core.paths import contained_path
from rbencore_nav.core.provenance import atomic_write_json, check_cache, file_digest, identity_record
from rbencore_nav.core.records import Demonstration, PrimitiveType, primitive_set
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.recipe.config import RecipeConfig

log = logging.getLogger(__name__)

SAMPLES_DIR = Path(__file__).resolve().parents[1] / "data" / "samples"
NAVITRACE_VAL_FRACTION = 0.25  # navitrace-sample: the last 25 % of the sorted sample ids are held out
SOURCES = ("highway", "nuscenes-sample", "navitrace-sample", "jsonl")
CACHE_FILE = "cache.json"
"""The stamp of a generated or converted data folder: the identity it was made from and its content hash."""


@dataclass(frozen=True)
class DataBundle:
    """Demonstrations and primitive types of one recipe run.

    Attributes:
        train: Training demonstrations (image paths absolute).
        val: Evaluation demonstrations (image paths absolute).
        types: Primitive types, canonical order.
        eval_gt: Planning eval bundle / reference GT folder, or NaviTrace parquet folder ("" when none).
        source: Where the data came from.
        eval_samples: NaviTrace sample ids of ``val`` (sorted) -- pass them as ``sample_ids`` to
            :func:`rbencore_nav.evaluation.evaluate.evaluate_reports` so that only held-out samples are
            scored; empty for the other sources (score every GT row).
    """

    train: tuple[Demonstration, ...]
    val: tuple[Demonstration, ...]
    types: tuple[PrimitiveType, ...]
    eval_gt: str
    source: str
    eval_samples: tuple[str, ...] = ()


def load_demos_jsonl(path: str | Path, *, allow_external_paths: bool = False) -> list[Demonstration]:
    """Read demonstrations; image paths are resolved (symlinks followed) against the JSONL file's folder.

    Args:
        path: The JSONL file.
        allow_external_paths: Accept image paths that resolve outside the file's folder (``../x``, an absolute
            path elsewhere, a symlink pointing out); without it they are refused naming file, line and field.

    Returns:
        The demonstrations, with absolute resolved image paths.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"demonstrations file not found: {path}")
    return demos_from_records(iter_jsonl(path), path, allow_external_paths=allow_external_paths)


def demos_from_records(records: Iterable[tuple[int, Mapping[str, Any]]], path: str | Path, *,
                       allow_external_paths: bool = False) -> list[Demonstration]:
    """Demonstrations from ``Demonstration.to_dict()`` records: those of the JSONL file ``path`` (read, or still in
    memory from the writer that wrote them there), image paths resolved as :func:`load_demos_jsonl` resolves them.

    Args:
        records: ``(line number, record)`` pairs, in the file's line order.
        path: The JSONL file they belong to (errors name its lines; image paths are resolved against its folder).
        allow_external_paths: See :func:`load_demos_jsonl`.

    Returns:
        The demonstrations, with absolute resolved image paths.
    """
    path = Path(path)
    out = []
    for i, rec in records:
        try:
            demo = Demonstration.from_dict(rec)
        except (ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"{path}:{i}: {exc}") from None
        images = tuple(str(contained_path(p, path.parent, where=f"{path}:{i}: field 'context.images[{j}]'",
                                          allow_external=allow_external_paths))
                       for j, p in enumerate(demo.context.images))
        out.append(dataclasses.replace(demo, context=dataclasses.replace(demo.context, images=images)))
    ids = [d.id for d in out]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: duplicate demonstration ids")
    return out


def _types(cfg: RecipeConfig, base: tuple[PrimitiveType, ...] | None = None) -> tuple[PrimitiveType, ...]:
    if base is None:
        base = primitive_set(cfg.data.domain, extra=cfg.data.extra_primitives)
    if cfg.data.primitives:
        by = {t.name: t for t in base}
        missing = [n for n in cfg.data.primitives if n not in by]
        if missing:
            raise KeyError(f"config data.primitives: unknown {missing}; valid: {list(by)}")
        return tuple(by[n] for n in cfg.data.primitives)
    return base


def _cap(demos: list[Demonstration], n: int) -> tuple[Demonstration, ...]:
    return tuple(demos[:n] if n > 0 else demos)


def cached_folder(out: Path, identity: dict[str, Any], build: Callable[[], Any], what: str) -> tuple[bool, Any]:
    """Reuse the data folder ``out`` when its stamp (:data:`CACHE_FILE`) was made from ``identity``, else run
    ``build()`` (which writes the folder) and stamp it.

    Args:
        out: The data folder.
        identity: What its content depends on (JSON-serialisable).
        build: Writes the folder's files; what it returns is handed back.
        what: The data's name, for the log.

    Returns:
        ``(reused, built)``: whether the folder was reused, and ``build()``'s result (None when reused).
    """
    stamp = out / CACHE_FILE
    if check_cache(stamp, identity).valid:
        log.debug("reusing %s in %s", what, out)
        return True, None
    stamp.unlink(missing_ok=True)  # a folder half rewritten by a failed build must not look valid
    built = build()
    atomic_write_json(stamp, identity_record(identity))
    return False, built


def _highway(cfg: RecipeConfig, root: Path) -> DataBundle:
    from rbencore_nav.datasets.highway.convert import GENERATOR_VERSION, generate_highway_demos
    from rbencore_nav.datasets.highway.texts import WEATHER

    out = root / "data" / "highway"
    want = {"source": "highway", "n_episodes": cfg.data.highway_episodes,
            "steps_per_episode": cfg.data.highway_steps, "seed": cfg.data.highway_seed,
            "dev_fraction": cfg.data.highway_dev_fraction, "test_fraction": cfg.data.highway_test_fraction,
            "generator": GENERATOR_VERSION}
    _, report = cached_folder(out, want, lambda: generate_highway_demos(
        out, n_episodes=want["n_episodes"], steps_per_episode=want["steps_per_episode"], seed=want["seed"],
        dev_fraction=want["dev_fraction"], test_fraction=want["test_fraction"]), "highway data")

    def split(name: str) -> list[Demonstration]:
        """One split: the records just generated (still in memory), else the cached folder's file."""
        if report is None:
            return load_demos_jsonl(out / f"{name}.jsonl")
        rows = [r for r in report.records if r["meta"]["split"] == name]  # written one per line, in this order
        return demos_from_records(enumerate(rows, 1), out / f"{name}.jsonl")

    types = _types(cfg, primitive_set("driving", extra=[WEATHER, *cfg.data.extra_primitives]))
    held = out / f"{cfg.data.eval_split}.jsonl"
    val = split(cfg.data.eval_split)
    if not val:
        raise ValueError(f"{held}: the {cfg.data.eval_split} split is empty (config data.highway_"
                         f"{cfg.data.eval_split}_fraction is 0 or too small for data.highway_episodes)")
    log.debug("highway: evaluating the %s split (%d scenes)", cfg.data.eval_split, min(len(val), cfg.data.max_val or len(val)))
    return DataBundle(_cap(split("train"), cfg.data.max_train),
                      _cap(val, cfg.data.max_val), types, str(out / "eval_bundle"), "highway")


def _nuscenes_sample(cfg: RecipeConfig, root: Path) -> DataBundle:
    from rbencore_nav.datasets.nuscenes.convert import convert_nuscenes

    src = SAMPLES_DIR / "nuscenes"
    splits = {}
    for split in ("train", "val"):
        out = root / "data" / f"nuscenes_{split}"
        annotations = src / f"data_samples_{split}.json"
        want = {"source": "nuscenes-sample", "split": split, "annotations": file_digest(annotations),
                "split_file": file_digest(src / "split.json"), "images": _folder_digests(src / "images")}
        def convert(a: Path = annotations, o: Path = out, s: str = split) -> None:
            convert_nuscenes(a, split_file=src / "split.json", split=s, images_dir=src / "images", out_dir=o)

        cached_folder(out, want, convert, f"converted nuScenes sample ({split})")
        splits[split] = load_demos_jsonl(out / "demos.jsonl")
    return DataBundle(_cap(splits["train"], cfg.data.max_train), _cap(splits["val"], cfg.data.max_val),
                      _types(cfg), str(root / "data" / "nuscenes_val" / "eval_bundle"), "nuscenes-sample")


def _folder_digests(folder: Path) -> dict[str, str]:
    """``{file name: SHA-256 (16 hex)}`` of a folder's files (a bundled sample's inputs)."""
    return {f.name: file_digest(f) for f in sorted(folder.iterdir()) if f.is_file()}


def split_by_sample(demos: list[Demonstration], val_fraction: float = NAVITRACE_VAL_FRACTION
                    ) -> tuple[list[Demonstration], list[Demonstration]]:
    """Deterministic train/val split of navigation demonstrations BY SAMPLE (no sample on both sides).

    The distinct ``meta["sample_id"]`` values are sorted; the last ``ceil(val_fraction * n)`` of them (at least
    one, at most ``n - 1``) are validation. Demonstration order is kept within each side.

    Args:
        demos: Navigation demonstrations (one per sample and embodiment), ``meta["sample_id"]`` set.
        val_fraction: Fraction of samples held out, in ``(0, 1)``.

    Returns:
        ``(train, val)`` new lists.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    missing = [d.id for d in demos if not d.meta.get("sample_id")]
    if missing:
        raise ValueError(f"demonstrations without meta.sample_id cannot be split by sample: {missing[:5]}")
    ids = sorted({d.meta["sample_id"] for d in demos})
    if len(ids) < 2:
        raise ValueError(f"need at least 2 samples to split by sample, got {len(ids)}")
    n_val = min(len(ids) - 1, max(1, math.ceil(val_fraction * len(ids))))
    val_ids = set(ids[len(ids) - n_val:])
    return ([d for d in demos if d.meta["sample_id"] not in val_ids],
            [d for d in demos if d.meta["sample_id"] in val_ids])


def _navitrace_sample(cfg: RecipeConfig, root: Path) -> DataBundle:
    """The bundled NaviTrace parquet (8 synthetic validation samples) with its precomputed VQA answers.

    Converted once into ``root/data/navitrace`` (reused while its stamp records the same input digests, see
    :func:`cached_folder`), then split by sample with :func:`split_by_sample`. ``eval_gt`` is the bundled parquet
    folder.
    """
    from rbencore_nav.datasets.navitrace.convert import convert_navitrace
    from rbencore_nav.vqa.backends import make_vqa_backend

    src = SAMPLES_DIR / "navitrace"
    responses = src / "responses.jsonl"
    out = root / "data" / "navitrace"
    config = {"source": "navitrace-sample", "parquet": str(src.resolve()), "responses": str(responses.resolve())}
    want = {"source": "navitrace-sample", "parquet": _folder_digests(src / "data"),
            "responses": file_digest(responses)}

    def convert() -> None:
        res = convert_navitrace(src, out, make_vqa_backend("precomputed", responses=responses), config=config)
        if res.n_failed:
            raise ValueError(f"{responses}: {res.n_failed} (sample, embodiment) keys have no usable VQA answer")

    cached_folder(out, want, convert, "converted NaviTrace sample")
    train, val = split_by_sample(load_demos_jsonl(out / "demos.jsonl"))
    train_c, val_c = _cap(train, cfg.data.max_train), _cap(val, cfg.data.max_val)
    samples = tuple(sorted({d.meta["sample_id"] for d in val_c}))
    log.info("navitrace-sample: %d train / %d val demonstrations (val samples %s)", len(train_c), len(val_c),
             list(samples))
    return DataBundle(train_c, val_c, _types(cfg), str(src), "navitrace-sample", samples)


def _jsonl(cfg: RecipeConfig) -> DataBundle:
    """User JSONL files: ``data.train`` (+ ``data.val``), or ``data.train`` divided by the scene split ``data.split``
    (then ``eval_samples`` are the split's held-out sample ids)."""
    if not cfg.data.train:
        raise ValueError("config data.source 'jsonl' needs data.train (and data.val or data.split for evaluation)")
    external = cfg.data.allow_external_paths
    demos = load_demos_jsonl(cfg.data.train, allow_external_paths=external)
    if not cfg.data.split:
        val = load_demos_jsonl(cfg.data.val, allow_external_paths=external) if cfg.data.val else []
        return DataBundle(_cap(demos, cfg.data.max_train), _cap(val, cfg.data.max_val), _types(cfg),
                          cfg.data.eval_gt, "jsonl")
    from rbencore_nav.datasets.navitrace.split import read_split, split_demos

    if cfg.data.val:
        raise ValueError(f"config data.split ({cfg.data.split}) and data.val ({cfg.data.val}) are exclusive: the "
                         "split's test side is the evaluation set")
    split = read_split(cfg.data.split)
    train, val = split_demos(demos, split, cfg.data.split)
    train_c, val_c = _cap(train, cfg.data.max_train), _cap(val, cfg.data.max_val)
    samples = tuple(sorted({d.meta["sample_id"] for d in val_c}))
    log.info("scene split %s: %d train / %d test demonstrations (%d test samples, %d test scenes)", cfg.data.split,
             len(train_c), len(val_c), len(samples), len(split.scenes("test")))
    return DataBundle(train_c, val_c, _types(cfg), cfg.data.eval_gt, "jsonl", samples)


def prepare_data(cfg: RecipeConfig, root: str | Path) -> DataBundle:
    """Load (generating or converting first when needed) the demonstrations of ``cfg`` under ``root``.

    Generated and converted sources are written under ``root/data`` by one process at a time: another process
    preparing the same root waits for it (:func:`rbencore_nav.core.locks.folder_lock`), then reuses its files.
    """
    root = Path(root)
    if cfg.data.source == "navitrace-sample" and cfg.data.domain != "navigation":
        raise ValueError(f"config data.source 'navitrace-sample' needs data.domain 'navigation', "
                         f"got {cfg.data.domain!r}")
    makers = {"highway": _highway, "nuscenes-sample": _nuscenes_sample, "navitrace-sample": _navitrace_sample}
    if cfg.data.source in makers:
        with folder_lock(root / "data", what="data cache", wait=True):
            return makers[cfg.data.source](cfg, root)
    if cfg.data.source == "jsonl":
        return _jsonl(cfg)
    raise ValueError(f"config data.source must be one of {', '.join(map(repr, SOURCES))}, got {cfg.data.source!r}")
