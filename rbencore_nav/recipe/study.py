"""Resumable ablation studies (paper Figs. 4, 9-12): one config field swept over values x refinement seeds.

A study is a grid of **cells**, one per ``(value, seed)``; each cell is a run directory
``<out>/cells/<name><value>_s<seed>/`` holding ``refine/``, ``bootstrap/``, ``predict/`` and ``eval.json``.
Driving recipes are scored with the planning presets of ``eval.metrics`` (UniAD / ST-P3 L2 and collision per
horizon), navigation recipes with its NaviTrace presets (score overall and per embodiment, held-out samples).

Protocol (the paper's): the **seed** of a cell is its refinement seed (posterior sampling, resampling and the
bootstrap stage's training); the warm start is trained ONCE with the recipe's own seed and shared by every cell
that does not change it. A swept field the warm start depends on (``warmstart.*``, ``train.*``, ``model.*``,
``data.*``, ``seed``) gets one warm start per value (``<out>/warmstart/<name><value>``); ``warmstart_per_seed``
trains one per seed too (training variance on top of refinement variance). ``refine.seed`` is a pseudo-field:
its values ARE the refinement seeds (``--values 0,1,...,31`` with one warm start: the paper's 32 seeds).

Resuming and change detection rely on the stages' own provenance: :func:`run_train_stage` / :func:`run_refine`
skip a stage finished with the same resolved config and inputs and (with ``overwrite``, the default for a study
folder) re-run one whose config or inputs changed; predictions + evaluation are cached in ``eval.json`` keyed by
the bootstrap stage's hash. A cell is **reused** when every one of its steps was skipped.

Baselines: each method of :data:`rbencore_nav.recipe.methods.METHODS` other than the ablated R&B-EnCoRe stage (and
listed in ``cfg.baselines``, as the demo does) is trained once with the base config under ``<out>/baselines/``,
predicted and evaluated with the same presets, plus constant velocity; the figures draw them as references.

Outputs in ``out``: ``ablation.csv`` (tidy: one row per cell x metric; columns ``param, value, K | d, seed,
metric, y, unit, n_samples, n_valid, n_invalid, n_fallback, reused, cell``), ``ablation.json`` (cells with their
resolved configs, metrics, counts, primitive frequencies and realised warm-start rates; baselines; the K-scaling
fit; env block with versions and git SHA; strict JSON) and the figures of :mod:`rbencore_nav.viz.study`.

Example:
    cfg = load_config("configs/tiny_driving.yaml")
    report = run_study(cfg, "runs/ablate_k", param="refine.k", values=[2, 4, 8, 16], seeds=(0, 1))
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rbencore_nav.core.provenance import atomic_write_json, check_cache, env_block, identity_record
from rbencore_nav.evaluation.report import EvalCounts, EvalOptions, EvalReport
from rbencore_nav.recipe.config import RecipeConfig

log = logging.getLogger(__name__)

REFINE_SEED = "refine.seed"
#: Short names of the usual fields (cell folder prefix and the CSV alias column ``fit-scaling`` defaults to).
SHORT: dict[str, str] = {"refine.k": "K", "warmstart.d": "d", REFINE_SEED: "refine_seed"}
CSV_COLUMNS = ("param", "value", "seed", "metric", "y", "unit", "n_samples", "n_valid", "n_invalid", "n_fallback",
               "reused", "cell")


@dataclass(frozen=True)
class Cell:
    """One ``(value, seed)`` of a study and where it lives.

    Attributes:
        value: Value of the swept field (the refinement seed itself for ``refine.seed``).
        seed: Refinement seed (``cfg.seed`` of refine and bootstrap).
        name: Folder name under ``cells/``.
        warm: Folder name under ``warmstart/`` of the warm start it uses.
    """

    value: Any
    seed: int
    name: str
    warm: str


@dataclass(frozen=True)
class StudyReport:
    """What :func:`run_study` did and wrote.

    Attributes:
        param: The swept field.
        cells: One record per cell (the ``cells`` list of ``ablation.json``).
        baselines: ``{method label: record}`` (metrics, counts, folder).
        fit: K-scaling fit (``ScalingFit.to_dict()`` + ``metric``, ``ok``) or None when not attempted.
        n_reused: Cells whose every step was skipped.
        files: Written outputs.
    """

    param: str
    cells: tuple[Mapping[str, Any], ...]
    baselines: Mapping[str, Any] = field(default_factory=dict)
    fit: Mapping[str, Any] | None = None
    n_reused: int = 0
    files: tuple[str, ...] = ()

    @property
    def fit_ok(self) -> bool:
        """False when a fit was attempted and refused or flagged degenerate."""
        return self.fit is None or bool(self.fit.get("ok"))


# ------------------------------------------------------------------------------------------ values and cells


def field_value(cfg: RecipeConfig, param: str) -> Any:
    """The current value of a dotted config field (``refine.k``, ``seed``); ``KeyError`` naming valid fields."""
    node: Any = cfg
    for part in param.split("."):
        if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
            valid = sorted(f.name for f in dataclasses.fields(node)) if dataclasses.is_dataclass(node) else []
            raise KeyError(f"ablation parameter {param!r}: no config field {part!r}; valid here: {valid} "
                           f"(or {REFINE_SEED!r})")
        node = getattr(node, part)
    return node


def _field_key(param: str) -> str:
    """The config key a swept value is written to (``refine.seed`` values are the recipe's ``seed``)."""
    return "seed" if param == REFINE_SEED else param


def value_config(cfg: RecipeConfig, param: str, value: Any) -> RecipeConfig:
    """``cfg`` with the swept ``param`` set to ``value``, built by the config resolver
    (:func:`rbencore_nav.recipe.config.config_with`: the same coercion and range checks as ``--set``).

    Raises:
        ConfigError: A value the resolver refuses (``"1"`` for a boolean, ``2.5`` for an integer, out of range).
    """
    from rbencore_nav.recipe.config import config_with

    return config_with(cfg, {_field_key(param): value}, f"ablation {param}={value}")


def check_values(cfg: RecipeConfig, param: str, values: Sequence[Any]) -> list[Any]:
    """The values of ``param`` as the config resolver reads them (strings as ``--set`` values), each checked by
    building its config (:func:`value_config`); distinct. ``refine.seed`` values are checked as ``seed``. A field the
    base checkpoint is built from (:func:`rbencore_nav.recipe.base.base_depends_on`) is refused."""
    from rbencore_nav.recipe.base import base_depends_on

    if not values:
        raise ValueError(f"ablation of {param}: no values given")
    if base_depends_on(param):
        raise ValueError(f"ablation of {param}: a study builds its base checkpoint once, from this field's configured "
                         "value, so every value would share one base; run one study per value (--set) instead")
    if param != REFINE_SEED:
        field_value(cfg, param)  # an unknown field: KeyError naming the valid ones
    out = [field_value(value_config(cfg, param, v), _field_key(param)) for v in values]
    if len(set(map(repr, out))) != len(out):
        raise ValueError(f"ablation of {param}: duplicate values in {list(values)}")
    return out


def warm_depends_on(param: str) -> bool:
    """Whether the warm start depends on the swept field (its section is one of
    :data:`rbencore_nav.recipe.stages.WARMSTART_SECTIONS`), so that each value needs a warm start of its own."""
    from rbencore_nav.recipe.stages import WARMSTART_SECTIONS

    return param.split(".")[0] in WARMSTART_SECTIONS


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def plan_cells(param: str, values: Sequence[Any], seeds: Sequence[int], *, warm_per_value: bool,
               warm_per_seed: bool = False) -> list[Cell]:
    """The grid, seeds outer: cell and warm-start folder names (``K16_s0`` in ``warmstart/shared``, ...)."""
    short = SHORT.get(param, param.replace(".", "_"))
    if param in (REFINE_SEED, "seed"):  # the values are the seeds (``seed`` also re-trains the warm start)
        pairs = [(v, int(v)) for v in values]
    else:
        pairs = [(v, int(s)) for s in seeds for v in values]
    cells = []
    for v, s in pairs:
        warm = f"{short}{_fmt_value(v)}" if warm_per_value else "shared"
        cells.append(Cell(v, s, f"{short}{_fmt_value(v)}_s{s}", f"{warm}_s{s}" if warm_per_seed else warm))
    return cells


def _check_seeds(cfg: RecipeConfig, seeds: Sequence[Any]) -> list[int]:
    """The refinement seeds, each checked as the config's ``seed`` (:func:`check_values` of ``refine.seed``)."""
    if not seeds:
        raise ValueError("ablation seeds: none given")
    return check_values(cfg, REFINE_SEED, seeds)


# ------------------------------------------------------------------------------------------ one cell


def metric_values(ev: Mapping[str, Any], presets: Sequence[str]) -> tuple[dict[str, float | None], dict[str, str]]:
    """``{"<preset>.<quantity>.<group>": value}`` and their units from a cell's ``{preset: EvalReport dict}``.

    The quantities are each family's reported numbers (``EvalReport.quantities``): planning ``l2`` (m) and
    ``collision`` (percent) per horizon (``1s`` .. ``avg``); NaviTrace ``score`` (0-100, 100 = the expert's path)
    ``overall`` and per embodiment.
    """
    values: dict[str, float | None] = {}
    units: dict[str, str] = {}
    for p in presets:
        for q in EvalReport.from_dict(ev[p]).quantities():
            key = f"{p}.{q.quantity}.{q.group}"
            values[key] = None if q.value is None or not math.isfinite(q.value) else float(q.value)
            units[key] = q.unit
    return values, units


def study_presets(cfg: RecipeConfig) -> tuple[str, ...]:
    """The registered presets of ``cfg.eval.metrics`` that score the recipe's domain (planning for driving,
    NaviTrace for navigation); when ``eval.metrics`` names none, the family's fallback metric (``navitrace`` for
    navigation; a driving recipe without a planning preset is an error)."""
    from rbencore_nav.metrics.registry import family_for_domain, metrics_for_domain

    valid = {s.name for s in metrics_for_domain(cfg.data.domain)}
    presets = tuple(m for m in cfg.eval.metrics if m in valid)
    if presets:
        return presets
    family = family_for_domain(cfg.data.domain)
    if family.fallback_metric is not None:
        log.info("eval.metrics %s has no %s preset; the study scores with %r", cfg.eval.metrics, family.name,
                 family.fallback_metric)
        return (family.fallback_metric,)
    raise ValueError(f"eval.metrics {cfg.eval.metrics} has no {family.name} preset for a {cfg.data.domain} recipe")


def headline_metric(cfg: RecipeConfig, presets: Sequence[str]) -> str:
    """The metric a study reports per cell (and fits for K): the family's headline, ``<preset>.collision.avg`` or
    ``<preset>.score.overall``."""
    from rbencore_nav.metrics.registry import get_metric

    quantity, group = get_metric(presets[0]).family.headline
    return f"{presets[0]}.{quantity}.{group}"


def eval_rows(data: Any) -> list[str]:
    """The GT rows a study scores: the evaluation demonstrations' rows in their order (``meta["sample_id"]``
    where the dataset has several demonstrations per GT row, as NaviTrace's embodiments; else the id, a
    planning token), or the data's ``eval_samples`` when it names them."""
    if data.eval_samples:
        return list(data.eval_samples)
    return list(dict.fromkeys(d.meta.get("sample_id", d.id) for d in data.val))


def _counts(ev: Mapping[str, Any], preset: str) -> dict[str, int]:
    c = EvalCounts.from_dict(ev[preset]["counts"])
    return {k: getattr(c, k) or 0 for k in ("n_samples", "n_valid", "n_invalid", "n_missing", "n_fallback")}


def _cached_eval(cache: Path, key: Mapping[str, Any], make: Callable[[], dict[str, Any]]) -> tuple[dict, bool]:
    """``(record, reused)``: ``cache`` when it was made from ``key`` (the one cache rule,
    :func:`rbencore_nav.core.provenance.check_cache`), else ``make()`` written there."""
    check = check_cache(cache, dict(key))
    if check.valid:
        return dict(check.record), True
    rec = {**make(), **identity_record(dict(key))}
    atomic_write_json(cache, rec)
    return rec, False


@dataclass(frozen=True)
class _Ctx:
    """What every cell shares: the base config, data, base checkpoint, evaluation GT and output folder."""

    cfg: RecipeConfig
    param: str
    out: Path
    data: Any
    base: Path
    gt: Any
    overwrite: bool
    presets: tuple[str, ...]
    warm_per_seed: bool = False
    shared_warm: bool = True

    def eval_key(self, cfg: RecipeConfig, stage_hash: str, mode: str) -> dict[str, Any]:
        """What an evaluation cache entry depends on: the trained stage, prediction settings, rows, presets."""
        return {"stage": stage_hash, "mode": mode, "max_new_tokens": cfg.predict.max_new_tokens,
                "batch_size": cfg.predict.batch_size, "val": [d.id for d in self.data.val],
                "eval_gt": self.data.eval_gt, "metrics": list(self.presets)}

    def predict_eval(self, run_dir: Path, pdir: Path, cfg: RecipeConfig, mode: str) -> dict[str, Any]:
        """Predict the evaluation split with ``run_dir`` into ``pdir`` and evaluate it."""
        from rbencore_nav.recipe.predict import predict_run

        pred = predict_run(run_dir, list(self.data.val), pdir, cfg.predict, mode=mode)
        return {"predict": dict(pred.summary), "eval": self.evaluate(pred.predictions_file)}

    def evaluate(self, pred_file: Path) -> dict[str, Any]:
        """``{preset: EvalReport dict, "parsed": ...}`` of one predictions file: the demo's evaluation of the
        evaluation rows (:func:`eval_rows`)."""
        from rbencore_nav.recipe.methods import score_predictions

        return score_predictions(pred_file, self.gt, self.presets, sample_ids=eval_rows(self.data)).to_dict()


def _warm(ctx: _Ctx, cell: Cell, cell_cfg: RecipeConfig) -> tuple[Path, Any]:
    """Train (or reuse) the cell's warm start: the cell's config when the warm start depends on the swept field
    (else the base config), with the base seed unless warm starts are per seed (or ``seed`` is swept)."""
    from rbencore_nav.recipe.stages import run_train_stage

    wcfg = ctx.cfg if cell.warm.startswith("shared") else cell_cfg
    if ctx.param != "seed":
        wcfg = value_config(wcfg, REFINE_SEED, cell.seed if ctx.warm_per_seed else ctx.cfg.seed)
    wdir = ctx.out / "warmstart" / cell.warm
    return wdir, run_train_stage(wcfg, "warmstart", wdir, ctx.data, ctx.base, overwrite=ctx.overwrite)


def cell_config(cfg: RecipeConfig, param: str, cell: Cell) -> RecipeConfig:
    """The resolved config of one cell: the swept value and the refinement seed applied (both through the config
    resolver, :func:`value_config`)."""
    vcfg = value_config(cfg, param, cell.value)
    return vcfg if param in ("seed", REFINE_SEED) else value_config(vcfg, REFINE_SEED, cell.seed)


def run_cell(ctx: _Ctx, cell: Cell) -> dict[str, Any]:
    """warm start -> refine -> bootstrap -> predict on val -> evaluation, each step skipped when finished."""
    from rbencore_nav.recipe.stages import run_refine, run_train_stage

    t0 = time.perf_counter()
    ccfg = cell_config(ctx.cfg, ctx.param, cell)
    point = ctx.out / "cells" / cell.name
    wdir, warm_stage = _warm(ctx, cell, ccfg)
    refined = run_refine(ccfg, wdir, point / "refine", ctx.data, overwrite=ctx.overwrite)
    if refined.refined is None:
        raise RuntimeError("run_study runs in a single process; it does not support torchrun ranks")
    boot = run_train_stage(ccfg, "bootstrap", point / "bootstrap", ctx.data, ctx.base, overwrite=ctx.overwrite,
                           refined=refined.refined)
    ev, ev_reused = _cached_eval(point / "eval.json", ctx.eval_key(ccfg, boot.config_hash, "reason"),
                                 lambda: ctx.predict_eval(boot.run_dir, point / "predict", ccfg, "reason"))
    values, units = metric_values(ev["eval"], ctx.presets)
    stats, warm = refined.record["primitive_stats"], warm_stage.record
    reused = bool(warm_stage.reused and refined.reused and boot.reused and ev_reused)
    return {"value": cell.value, "seed": cell.seed, "cell": cell.name, "dir": str(point), "warm_dir": str(wdir),
            "k": ccfg.refine.k, "d": ccfg.warmstart.d, "config": ccfg.to_dict(), "metrics": values, "units": units,
            "counts": _counts(ev["eval"], ctx.presets[0]), "refined_freq":
                {p["name"]: float(p["freq_refined"]) for p in stats["primitives"]},
            "candidate_freq": {p["name"]: float(p["freq_candidates"]) for p in stats["primitives"]},
            "n_refined": int(stats["n_demos"]), "n_candidates": int(stats["n_candidates"]),
            "warm_keep_rate": dict(warm.get("keep_rate", {})), "n_warm_traces": int(warm.get("n_traces", 0)),
            "mean_ess": float(stats["mean_ess"]), "mean_tokens": ev["predict"].get("mean_tokens"),
            "reused": reused, "seconds": round(time.perf_counter() - t0, 2)}


# ------------------------------------------------------------------------------------------ baselines


def _baseline_methods(cfg: RecipeConfig) -> list[Any]:
    """The demo's methods except the ablated stage (``bootstrap``), filtered as the demo filters them."""
    from rbencore_nav.recipe.methods import METHODS, method_enabled

    return [m for m in METHODS if m.run != "bootstrap" and method_enabled(m, cfg)]


def run_baselines(ctx: _Ctx) -> dict[str, dict[str, Any]]:
    """Train (once), predict and evaluate every baseline method with the base config, plus constant velocity."""
    from rbencore_nav.recipe.predict import predict_zero_shot
    from rbencore_nav.recipe.stages import STAGES, run_train_stage

    out: dict[str, dict[str, Any]] = {}
    root = ctx.out / "baselines"
    for m in _baseline_methods(ctx.cfg):
        pdir = root / "predict" / f"{m.run}_{m.mode}"
        if m.mode == "zeroshot":
            key = {"zeroshot": str(ctx.base), **ctx.eval_key(ctx.cfg, "base", m.mode)}

            def make(pdir: Path = pdir) -> dict[str, Any]:
                pred = predict_zero_shot(ctx.base, list(ctx.data.val), pdir, ctx.cfg.predict, model=ctx.cfg.model,
                                         types=ctx.data.types)
                return {"predict": dict(pred.summary), "eval": ctx.evaluate(pred.predictions_file)}
        elif m.run in STAGES:
            # the random-primitives baseline IS the shared warm start when there is one (same config and seed)
            shared = ctx.out / "warmstart" / "shared"
            rdir = shared if m.run == "warmstart" and ctx.shared_warm else root / m.run
            parent = STAGES[m.run].parent  # all_noreason continues the all run (trained first: METHODS order)
            rec = run_train_stage(ctx.cfg, m.run, rdir, ctx.data, ctx.base, overwrite=ctx.overwrite,
                                  parent=None if parent is None else root / parent)
            key = ctx.eval_key(ctx.cfg, rec.config_hash, m.mode)

            def make(rdir: Path = rdir, pdir: Path = pdir, mode: str = m.mode) -> dict[str, Any]:
                return ctx.predict_eval(rdir, pdir, ctx.cfg, mode)
        else:
            log.warning("ablate: baseline %r (run %r) is neither a training stage nor zero-shot; left out",
                        m.label, m.run)
            continue
        ev, _ = _cached_eval(pdir / "eval.json", key, make)
        out[m.label] = _baseline_record(ctx, ev, str(pdir))
    for label, make in REFERENCE_PLANNERS.get(ctx.cfg.data.domain, {}).items():
        out[label] = make(ctx)
    return out


def _baseline_record(ctx: _Ctx, ev: Mapping[str, Any], where: str) -> dict[str, Any]:
    values, units = metric_values(ev["eval"], ctx.presets)
    return {"metrics": values, "units": units, "counts": _counts(ev["eval"], ctx.presets[0]), "dir": where}


def _constant_velocity(ctx: _Ctx) -> dict[str, Any]:
    from rbencore_nav.core.records import write_jsonl
    from rbencore_nav.recipe.references import constant_velocity_predictions

    pdir = ctx.out / "baselines" / "predict" / "constant_velocity"
    rows = [{"token": t, "trajectory": traj, "parse_failed": False}
            for t, traj in constant_velocity_predictions(list(ctx.data.val)).items()]
    write_jsonl(pdir / "predictions.jsonl", rows)
    ev = {"eval": ctx.evaluate(pdir / "predictions.jsonl")}
    return _baseline_record(ctx, ev, str(pdir))


REFERENCE_PLANNERS: dict[str, dict[str, Callable[[Any], dict[str, Any]]]] = {
    "driving": {"Constant velocity": _constant_velocity}}
"""Reference rows that need no training, per demonstration domain (a study adds those of its domain)."""


# ------------------------------------------------------------------------------------------ outputs


def tidy_rows(param: str, cells: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per cell x metric (:data:`CSV_COLUMNS` plus the ``K`` / ``d`` alias of ``value``), metrics first,
    then ``refined_freq.<primitive>`` (fraction), ``mean_ess`` and ``mean_tokens``."""
    alias = SHORT.get(param)
    rows = []
    for c in cells:
        extra = {**{f"refined_freq.{k}": (v, "fraction") for k, v in c["refined_freq"].items()},
                 "mean_ess": (c["mean_ess"], "samples"), "mean_tokens": (c["mean_tokens"], "tokens")}
        items = [(m, v, c["units"].get(m, "")) for m, v in c["metrics"].items()]
        items += [(m, v, u) for m, (v, u) in extra.items()]
        for metric, y, unit in items:
            row = {"param": param, "value": c["value"], "seed": c["seed"], "metric": metric,
                   "y": "" if y is None else y, "unit": unit, **{k: c["counts"][k] for k in CSV_COLUMNS[6:10]},
                   "reused": c["reused"], "cell": c["cell"]}
            if alias is not None:
                row = {"param": param, "value": c["value"], alias: c["value"], **row}
            rows.append(row)
    return rows


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write dict rows as CSV (header = the first row's keys)."""
    import csv
    import io

    from rbencore_nav.core.provenance import atomic_write_text

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]) if rows else list(CSV_COLUMNS), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(path, buf.getvalue())


def fit_study(cells: Sequence[Mapping[str, Any]], metric: str, *, n_boot: int = 2000) -> dict[str, Any]:
    """Fit ``y = (a/K)^b + c`` to ``metric`` over the cells; never raises on a refused or failed fit.

    Returns:
        ``ScalingFit.to_dict()`` plus ``metric``, ``ok`` (no degeneracy flag) and ``note``; a refused fit (fewer
        than 3 distinct K, a missing value) has null parameters and its reason in ``degenerate``.
    """
    from rbencore_nav.metrics.scaling import fit_k_scaling, unfitted

    pts = [(float(c["k"]), c["metrics"].get(metric)) for c in cells]
    if any(y is None for _, y in pts):
        if metric not in cells[0]["metrics"]:
            raise ValueError(f"fit metric {metric!r} is not a study metric; valid: {', '.join(cells[0]['metrics'])}")
        fit, note = unfitted([k for k, _ in pts], "invalid_values"), "some cells have no value for the metric"
    else:
        ks, ys = [k for k, _ in pts], [float(y) for _, y in pts]
        try:
            fit, note = fit_k_scaling(ks, ys, n_boot=n_boot, seed=0), ""
        except ValueError as exc:
            fit, note = unfitted(ks, "few_k"), f"refused: {exc}"
        except RuntimeError as exc:
            fit, note = unfitted(ks), str(exc)
    d = fit.to_dict()
    if fit.boot_params is not None:
        import numpy as np

        grid = np.geomspace(min(ks), max(ks), 100)
        lo, hi = fit.predict_band(grid)
        d["band"] = {"k": grid.tolist(), "low": lo.tolist(), "high": hi.tolist()}
    return {**d, "formula": None if "a" in d and d["a"] is None else fit.formula(), "metric": metric,
            "ok": not fit.degenerate, "note": note or ", ".join(fit.degenerate)}


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (for strict JSON); numpy scalars become Python ones."""
    if type(obj).__module__ == "numpy" and hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    return obj


# ------------------------------------------------------------------------------------------ entry point


def _progress_line(i: int, n: int, cell: Cell, rec: Mapping[str, Any], run_times: list[float], param: str,
                   headline: str) -> str:
    left = n - i
    eta = (sum(run_times) / len(run_times)) * left if run_times else 0.0
    y = rec["metrics"].get(headline)
    shown = "n/a" if y is None else f"{y:.3f} {rec['units'].get(headline, '')}".strip()
    how = "reused" if rec["reused"] else f"ran in {rec['seconds']:.1f} s"
    return (f"ablate cell {i}/{n} {param}={_fmt_value(cell.value)} seed {cell.seed}: {how}; {headline} {shown}; "
            f"ETA {eta:.0f} s")


def run_study(cfg: RecipeConfig, out_dir: str | Path, *, param: str, values: Sequence[Any],
              seeds: Sequence[int] = (0,), data_root: str | Path | None = None, fit_metric: str | None = None,
              n_boot: int = 2000, baselines: bool = True, warmstart_per_seed: bool = False, overwrite: bool = True,
              figures: bool = True) -> StudyReport:
    """Run (or resume) the study of ``param`` over ``values`` x ``seeds`` and write its table, JSON and figures.

    Args:
        cfg: The base recipe (driving domain; its seed prepares the data, the base checkpoint and the warm start).
        out_dir: Study folder; re-running resumes (finished cells are reused).
        param: Any dotted config field (``refine.k``, ``warmstart.d``, ``refine.temperature``, ...) or
            ``refine.seed`` (values are refinement seeds; ``seeds`` is then ignored).
        values: Values of ``param`` (typed like the field); distinct.
        seeds: Refinement seeds; each (value, seed) is a cell.
        data_root: Where data and the tiny base are cached (default: ``out_dir``).
        fit_metric: Metric reported per cell and fitted for ``refine.k`` (default: the first preset's
            ``collision.avg`` for driving, ``score.overall`` for navigation).
        n_boot: Bootstrap resamples of the fit's CI (effective with several seeds per K).
        baselines: Also train / evaluate the baseline methods (reference lines of the figures).
        warmstart_per_seed: Train one warm start per seed (and value) instead of sharing one.
        overwrite: Re-run a cell step whose config or inputs changed (False: refuse, naming what differs).
        figures: Write the figures (:func:`rbencore_nav.viz.study.write_study_figures`).

    Returns:
        The :class:`StudyReport` (the same content is in ``out_dir/ablation.json``).

    Raises:
        ValueError: Bad field, values or seeds, no preset for the domain, or no evaluation data.
    """
    from rbencore_nav.core.progress import progress_bar
    from rbencore_nav.evaluation.evaluate import load_gt
    from rbencore_nav.recipe.base import resolve_base
    from rbencore_nav.recipe.data import prepare_data

    vals, seed_list = check_values(cfg, param, values), _check_seeds(cfg, seeds)
    presets = study_presets(cfg)
    per_value = warm_depends_on(param)
    cells = plan_cells(param, vals, seed_list, warm_per_value=per_value, warm_per_seed=warmstart_per_seed)
    out = Path(out_dir)
    root = Path(data_root) if data_root is not None else out
    data = prepare_data(cfg, root)
    if not data.val or not data.eval_gt:
        raise ValueError(f"ablate needs evaluation data (data.val and data.eval_gt); source {data.source!r} has "
                         f"{len(data.val)} val demonstrations and eval_gt={data.eval_gt!r}")
    base = resolve_base(cfg, root, data.train, data.types)
    gt = load_gt(presets, data.eval_gt, EvalOptions(sample_ids=eval_rows(data)))
    ctx = _Ctx(cfg, param, out, data, base, gt, overwrite, presets, warmstart_per_seed,
               shared_warm=not per_value and not warmstart_per_seed)
    headline = fit_metric or headline_metric(cfg, presets)
    records, run_times = [], []
    with progress_bar(len(cells), desc=f"ablate {param}", unit="cell") as bar:
        for i, cell in enumerate(cells, 1):
            rec = run_cell(ctx, cell)
            records.append(rec)
            if not rec["reused"]:
                run_times.append(rec["seconds"])
            log.info("%s", _progress_line(i, len(cells), cell, rec, run_times, param, headline))
            bar.update(1)
    base_recs = run_baselines(ctx) if baselines else {}
    fit = fit_study(records, headline, n_boot=n_boot) if param == "refine.k" else None
    return _write(ctx, records, base_recs, fit, {"values": vals, "seeds": seed_list, "fit_metric": headline,
                                                 "warmstart_per_seed": warmstart_per_seed}, figures)


def aggregate_metrics(cells: Sequence[Mapping[str, Any]], presets: Sequence[str]) -> list[str]:
    """The per-preset aggregate metrics the figures show: ``*.avg`` (planning) and ``*.overall`` (NaviTrace)."""
    keys = list(cells[0]["metrics"]) if cells else []
    return [k for p in presets for k in keys if k.startswith(f"{p}.") and k.rsplit(".", 1)[-1] in ("avg", "overall")]


def _write(ctx: _Ctx, cells: list[dict[str, Any]], baselines: dict[str, Any], fit: dict[str, Any] | None,
           spec: dict[str, Any], figures: bool) -> StudyReport:
    out = ctx.out
    n_reused = sum(bool(c["reused"]) for c in cells)
    files = [write_csv(out / "ablation.csv", tidy_rows(ctx.param, cells))]
    resolved = {"param": ctx.param, **spec, "recipe": ctx.cfg.to_dict()}
    study = strict({"param": ctx.param, "column": SHORT.get(ctx.param, ctx.param), **spec,
                    "protocol": "refinement seeds share the warm start unless it depends on the swept field",
                    "presets": list(ctx.presets), "headline_metrics": aggregate_metrics(cells, ctx.presets), "cells": cells, "baselines": baselines, "fit": fit,
                    "counts": {"n_cells": len(cells), "n_reused": n_reused, "n_run": len(cells) - n_reused},
                    "config": ctx.cfg.to_dict(), "env": env_block(resolved)})
    if figures:
        from rbencore_nav.viz.study import write_study_figures

        files += write_study_figures(study, out)
    files.append(out / "ablation.json")
    study["files"] = [str(f) for f in files]
    atomic_write_json(out / "ablation.json", study, allow_nan=False)
    if fit is not None and not fit["ok"]:
        log.warning("K-scaling fit of %s is not trustworthy: %s", fit["metric"], fit["note"])
    return StudyReport(ctx.param, tuple(cells), baselines, fit, n_reused, tuple(str(f) for f in files))
