"""Where a recipe's demonstrations come from: generated highway-env data, the bundled nuScenes-format sample,
the bundled NaviTrace sample, or user JSONL files (``rbencore-nav convert ...`` output)."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

from rbencore_nav.core.locks import folder_lock
from rbencore_nav.core.paths import contained_path
from rbencore_nav.core.records import Demonstration, PrimitiveType, primitive_set
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.recipe.config import RecipeConfig

log = logging.getLogger(__name__)

SAMPLES_DIR = Path(__file__).resolve().parents[1] / "data" / "samples"
NAVITRACE_VAL_FRACTION = 0.25  # navitrace-sample: the last 25 % of the sorted sample ids are held out
SOURCES = ("highway", "nuscenes-sample", "navitrace-sample", "jsonl")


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
    out = []
    for i, rec in iter_jsonl(path):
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


def _highway(cfg: RecipeConfig, root: Path) -> DataBundle:
    from rbencore_nav.datasets.highway.convert import GENERATOR_VERSION, generate_highway_demos
    from rbencore_nav.datasets.highway.texts import WEATHER

    out = root / "data" / "highway"
    want = {"n_episodes": cfg.data.highway_episodes, "steps_per_episode": cfg.data.highway_steps,
            "seed": cfg.data.highway_seed, "dev_fraction": cfg.data.highway_dev_fraction,
            "test_fraction": cfg.data.highway_test_fraction, "generator": GENERATOR_VERSION}
    report = out / "report.json"
    have = json.loads(report.read_text())["config"] if report.is_file() else {}
    if any(have.get(k) != v for k, v in want.items()):
        generate_highway_demos(out, n_episodes=want["n_episodes"], steps_per_episode=want["steps_per_episode"],
                               seed=want["seed"], dev_fraction=want["dev_fraction"],
                               test_fraction=want["test_fraction"])
    else:
        log.debug("reusing highway data in %s", out)
    types = _types(cfg, primitive_set("driving", extra=[WEATHER, *cfg.data.extra_primitives]))
    held = out / f"{cfg.data.eval_split}.jsonl"
    val = load_demos_jsonl(held)
    if not val:
        raise ValueError(f"{held}: the {cfg.data.eval_split} split is empty (config data.highway_"
                         f"{cfg.data.eval_split}_fraction is 0 or too small for data.highway_episodes)")
    log.debug("highway: evaluating the %s split (%d scenes)", cfg.data.eval_split, min(len(val), cfg.data.max_val or len(val)))
    return DataBundle(_cap(load_demos_jsonl(out / "train.jsonl"), cfg.data.max_train),
                      _cap(val, cfg.data.max_val), types, str(out / "eval_bundle"), "highway")


def _nuscenes_sample(cfg: RecipeConfig, root: Path) -> DataBundle:
    from rbencore_nav.datasets.nuscenes.convert import convert_nuscenes

    src = SAMPLES_DIR / "nuscenes"
    splits = {}
    for split in ("train", "val"):
        out = root / "data" / f"nuscenes_{split}"
        if not (out / "demos.jsonl").is_file():
            convert_nuscenes(src / f"data_samples_{split}.json", split_file=src / "split.json", split=split,
                             images_dir=src / "images", out_dir=out)
        splits[split] = load_demos_jsonl(out / "demos.jsonl")
    return DataBundle(_cap(splits["train"], cfg.data.max_train), _cap(splits["val"], cfg.data.max_val),
                      _types(cfg), str(root / "data" / "nuscenes_val" / "eval_bundle"), "nuscenes-sample")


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

    Converted once into ``root/data/navitrace`` (reused while ``report.json`` records the same inputs), then
    split by sample with :func:`split_by_sample`. ``eval_gt`` is the bundled parquet folder.
    """
    from rbencore_nav.datasets.navitrace.convert import convert_navitrace
    from rbencore_nav.vqa.backends import make_vqa_backend

    src = SAMPLES_DIR / "navitrace"
    responses = src / "responses.jsonl"
    out = root / "data" / "navitrace"
    want = {"source": "navitrace-sample", "parquet": str(src.resolve()), "responses": str(responses.resolve())}
    report = out / "report.json"
    have = json.loads(report.read_text()).get("config", {}) if report.is_file() else {}
    if have != want or not (out / "demos.jsonl").is_file():
        res = convert_navitrace(src, out, make_vqa_backend("precomputed", responses=responses), config=want)
        if res.n_failed:
            raise ValueError(f"{responses}: {res.n_failed} (sample, embodiment) keys have no usable VQA answer")
    else:
        log.info("reusing converted NaviTrace sample in %s", out)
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
