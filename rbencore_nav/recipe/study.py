"""K and d ablations: the recipe re-run per value of one parameter, evaluated open loop (paper Fig. 12, App. D).

Supported parameters:
    * ``refine.k``     number of posterior samples K. ONE warmstart per seed (``warmstart_s<seed>/``, trained
      with the recipe's own config) is shared by every K; per K: refine (K) -> bootstrap -> predict on val ->
      UniAD / ST-P3 evaluation, in ``k<K>_s<seed>/{refine,bootstrap,predict}``. With >= 3 distinct K the
      scaling law ``y = (a/K)^b + c`` is fitted to the collision rate (:func:`fit_k_scaling`).
    * ``warmstart.d``  reasoning-dropout rate d. Per d: warmstart -> refine -> bootstrap -> predict -> eval in
      ``d<d>_s<seed>/{warmstart,refine,bootstrap,predict}``.

Seeds: each seed replaces ``cfg.seed`` for training, dropout, sampling and resampling. The data (and the tiny
base checkpoint) are prepared ONCE with the recipe's own seed, so every (value, seed) run sees the same
demonstrations and starts from the same base weights; the seeds measure training/sampling variance only.

Resuming: finished training and refine stages are skipped by :func:`run_train_stage` / :func:`run_refine`
(an interrupted refine resumes from its shard); predictions + evaluation are
cached in ``<point>/eval.json`` keyed by the bootstrap stage's config hash. Re-running the same command
therefore only does the missing work.

Outputs in ``out_dir``: ``ablation.csv`` (one row per (value, seed); the value column is ``k`` or ``d`` so
``rbencore-nav fit-scaling ablation.csv --k-col k --y-col uniad_col_avg`` works directly), ``ablation.json``
(rows, fit, config, env block), ``metrics_vs_<k|d>.png``, ``primitive_freq_vs_<k|d>.png`` and, for K,
``k_scaling.png``.

Example:
    cfg = load_config("configs/tiny_driving.yaml")
    report = run_ablation(cfg, "runs/ablate_k", param="refine.k", values=[2, 4, 8, 16], seeds=(0, 1))
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import atomic_write_json, atomic_write_text, config_hash, env_block
from rbencore_nav.recipe.config import RecipeConfig

log = logging.getLogger(__name__)

#: Ablatable parameter -> CSV value column.
SUPPORTED: dict[str, str] = {"refine.k": "k", "warmstart.d": "d"}
CONVENTIONS = ("uniad", "stp3")
HORIZONS = ("1s", "2s", "3s", "avg")
#: Metric columns, e.g. ``uniad_l2_avg`` (m) and ``uniad_col_avg`` (percent).
METRIC_COLUMNS = tuple(f"{c}_{m}_{h}" for c in CONVENTIONS for m in ("l2", "col") for h in HORIZONS)
DEFAULT_FIT_COL = "uniad_col_avg"


@dataclass(frozen=True)
class AblationRow:
    """The result of one (value, seed) run.

    Attributes:
        param: Ablated parameter (``refine.k`` or ``warmstart.d``).
        value: Its value (int for K, float for d).
        seed: Recipe seed of the run.
        metrics: ``METRIC_COLUMNS`` -> value; L2 in metres, collision in percent (open loop, val split).
        n_samples: Evaluated demonstrations.
        n_parse_failed: Predictions whose trajectory could not be parsed (scored as stationary).
        mean_tokens: Mean generated tokens per prediction.
        mean_ess: Mean effective sample size of the refine stage's importance weights.
        refined_freq: Primitive name -> frequency in the refined traces (0..1).
        run_dir: The run's folder.
    """

    param: str
    value: int | float
    seed: int
    metrics: Mapping[str, float]
    n_samples: int
    n_parse_failed: int
    mean_tokens: float
    mean_ess: float
    refined_freq: Mapping[str, float]
    run_dir: str

    def flat(self) -> dict[str, Any]:
        """One CSV row: value column (``k``/``d``), seed, metrics, counts, ``freq_<primitive>``, run_dir."""
        return {SUPPORTED[self.param]: self.value, "seed": self.seed, **dict(self.metrics),
                "n_samples": self.n_samples, "n_parse_failed": self.n_parse_failed, "mean_tokens": self.mean_tokens,
                "mean_ess": self.mean_ess, **{f"freq_{k}": v for k, v in self.refined_freq.items()},
                "run_dir": self.run_dir}

    def to_dict(self) -> dict[str, Any]:
        return {"param": self.param, "value": self.value, "seed": self.seed, "metrics": dict(self.metrics),
                "n_samples": self.n_samples, "n_parse_failed": self.n_parse_failed, "mean_tokens": self.mean_tokens,
                "mean_ess": self.mean_ess, "refined_freq": dict(self.refined_freq), "run_dir": self.run_dir}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AblationRow:
        return cls(param=d["param"], value=d["value"], seed=int(d["seed"]), metrics=dict(d["metrics"]),
                   n_samples=int(d["n_samples"]), n_parse_failed=int(d["n_parse_failed"]),
                   mean_tokens=float(d["mean_tokens"]), mean_ess=float(d["mean_ess"]),
                   refined_freq=dict(d["refined_freq"]), run_dir=str(d["run_dir"]))


@dataclass(frozen=True)
class AblationReport:
    """All rows of an ablation plus the K-scaling fit (or why there is none) and the written files.

    Attributes:
        param: Ablated parameter.
        rows: One :class:`AblationRow` per (seed, value), seeds outer.
        fit: ``ScalingFit.to_dict()`` plus ``y_col`` (``refine.k`` only), or None.
        fit_note: Why there is no fit ("" when there is one, or for ``warmstart.d``).
        files: Written outputs (CSV, JSON, plots).
        config: The base recipe config (before per-run value/seed overrides).
    """

    param: str
    rows: tuple[AblationRow, ...]
    fit: Mapping[str, Any] | None = None
    fit_note: str = ""
    files: tuple[str, ...] = ()
    config: Mapping[str, Any] = field(default_factory=dict)

    @property
    def column(self) -> str:
        return SUPPORTED[self.param]

    def to_dict(self) -> dict[str, Any]:
        return {"param": self.param, "column": self.column, "rows": [r.to_dict() for r in self.rows],
                "fit": None if self.fit is None else dict(self.fit), "fit_note": self.fit_note,
                "files": list(self.files), "config": dict(self.config)}


# ------------------------------------------------------------------------------------------ validation


def _check_values(param: str, values: Sequence[Any]) -> list[int | float]:
    """Validated, typed values (ints for K, floats for d); no duplicates."""
    if param not in SUPPORTED:
        raise ValueError(f"ablation parameter {param!r} is not supported; supported: {', '.join(SUPPORTED)}")
    if not values:
        raise ValueError(f"ablation of {param}: no values given")
    out: list[int | float] = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"ablation of {param}: value {v!r} is not a number") from None
        if param == "refine.k":
            if not (math.isfinite(f) and f == int(f) and f >= 1):
                raise ValueError(f"ablation of refine.k: K must be an integer >= 1, got {v!r}")
            out.append(int(f))
        else:
            if not (math.isfinite(f) and 0.0 <= f <= 1.0):
                raise ValueError(f"ablation of warmstart.d: d must be in [0, 1], got {v!r}")
            out.append(f)
    if len(set(out)) != len(out):
        raise ValueError(f"ablation of {param}: duplicate values in {list(values)}")
    return out


def _check_seeds(seeds: Sequence[Any]) -> list[int]:
    try:
        out = [int(s) for s in seeds]
    except (TypeError, ValueError):
        raise ValueError(f"ablation seeds must be integers, got {list(seeds)}") from None
    if not out or any(s < 0 for s in out) or len(set(out)) != len(out):
        raise ValueError(f"ablation seeds must be distinct non-negative integers, got {list(seeds)}")
    return out


def with_value(cfg: RecipeConfig, param: str, value: int | float) -> RecipeConfig:
    section, key = param.split(".")
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **{key: value})})


def point_name(param: str, value: int | float, seed: int) -> str:
    """Run folder name of one (value, seed), e.g. ``k16_s0`` or ``d0.5_s1``."""
    return f"{SUPPORTED[param]}{value:g}_s{seed}"


# ------------------------------------------------------------------------------------------ one run


def _refine(cfg: RecipeConfig, warm_dir: Path, run_dir: Path, data: Any) -> dict[str, Any]:
    """:func:`run_refine` (which skips a finished refine of the same config), single process only."""
    from rbencore_nav.recipe.stages import run_refine

    out = run_refine(cfg, warm_dir, run_dir, data)
    if "primitive_stats" not in out:
        raise RuntimeError("run_ablation runs in a single process; it does not support torchrun ranks")
    return out


def _predict_eval(cfg: RecipeConfig, point: Path, boot: Mapping[str, Any], data: Any) -> dict[str, Any]:
    """Predict the val split with the bootstrapped run and evaluate it; cached in ``point/eval.json``."""
    from rbencore_nav.recipe.demo import evaluate_predictions
    from rbencore_nav.recipe.predict import predict_run

    ids = [d.id for d in data.val]
    key = {"bootstrap": boot["config_hash"], "max_new_tokens": cfg.predict.max_new_tokens,
           "batch_size": cfg.predict.batch_size, "val": ids, "eval_gt": data.eval_gt}
    cache = point / "eval.json"
    if cache.is_file():
        rec = json.loads(cache.read_text())
        if rec.get("key_hash") == config_hash(key):
            log.info("predictions + evaluation already in %s; skipping", cache)
            return rec
    pdir = point / "predict"
    pred = predict_run(point / "bootstrap", list(data.val), pdir, mode="reason",
                       max_new_tokens=cfg.predict.max_new_tokens, batch_size=cfg.predict.batch_size)
    rec = {"predict": pred, "eval": evaluate_predictions(pdir, data.eval_gt, ids), "key": key,
           "key_hash": config_hash(key)}
    atomic_write_json(cache, rec)
    return rec


def _make_row(param: str, value: int | float, seed: int, point: Path, refine: Mapping[str, Any],
              ev: Mapping[str, Any]) -> AblationRow:
    metrics = {}
    for conv in CONVENTIONS:
        for short, name in (("l2", "l2"), ("col", "collision")):
            for h in HORIZONS:
                metrics[f"{conv}_{short}_{h}"] = float(ev["eval"][conv][name][h])
    stats = refine["primitive_stats"]
    return AblationRow(param=param, value=value, seed=seed, metrics=metrics,
                       n_samples=int(ev["eval"]["n_samples"]), n_parse_failed=int(ev["predict"]["n_parse_failed"]),
                       mean_tokens=float(ev["predict"]["mean_tokens"]), mean_ess=float(stats["mean_ess"]),
                       refined_freq={p["name"]: float(p["freq_refined"]) for p in stats["primitives"]},
                       run_dir=str(point))


def _run_point(cfg: RecipeConfig, param: str, value: int | float, out: Path, data: Any, base: Path) -> AblationRow:
    """One (value, seed): [warmstart] -> refine -> bootstrap -> predict -> eval (``cfg`` carries the seed)."""
    from rbencore_nav.recipe.stages import run_train_stage

    vcfg = with_value(cfg, param, value)
    point = out / point_name(param, value, cfg.seed)
    if param == "refine.k":
        warm = out / f"warmstart_s{cfg.seed}"
        run_train_stage(cfg, "warmstart", warm, data, base)  # shared by every K of this seed
    else:
        warm = point / "warmstart"
        run_train_stage(vcfg, "warmstart", warm, data, base)
    refine = _refine(vcfg, warm, point / "refine", data)
    boot = run_train_stage(vcfg, "bootstrap", point / "bootstrap", data, base,
                           refined=str(point / "refine" / "refined.jsonl"))
    ev = _predict_eval(vcfg, point, boot, data)
    row = _make_row(param, value, cfg.seed, point, refine, ev)
    log.warning("ablate %s=%s seed %d: UniAD L2 %.3f m, col %.3f %%", param, value, cfg.seed,
                row.metrics["uniad_l2_avg"], row.metrics["uniad_col_avg"])
    return row


# ------------------------------------------------------------------------------------------ outputs


def rows_csv(rows: Sequence[AblationRow]) -> str:
    """CSV text of ``rows`` (header = union of the flat keys, first-seen order)."""
    flat = [r.flat() for r in rows]
    cols: list[str] = []
    for f in flat:
        cols += [k for k in f if k not in cols]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    writer.writeheader()
    writer.writerows(flat)
    return buf.getvalue()


def _by_value(rows: Sequence[AblationRow], get: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted distinct values, mean and std (ddof=0) over seeds of ``get(row)``."""
    xs = sorted({r.value for r in rows})
    ys = [np.array([get(r) for r in rows if r.value == x], dtype=np.float64) for x in xs]
    return np.array(xs, dtype=np.float64), np.array([y.mean() for y in ys]), np.array([y.std() for y in ys])


def plot_metrics(rows: Sequence[AblationRow], path: Path) -> Path:
    """2x2 panels (UniAD / ST-P3 x L2 / collision) of the metric vs the ablated value, mean ± std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    param = rows[0].param
    fig, axes = plt.subplots(2, 2, figsize=(8.0, 5.6), dpi=110, sharex=True)
    panels = [(c, s, lab) for c in CONVENTIONS for s, lab in (("l2", "L2 avg (m)"), ("col", "collision avg (%)"))]
    for ax, (conv, short, label) in zip(axes.flat, panels, strict=True):
        x, m, s = _by_value(rows, lambda r, k=f"{conv}_{short}_avg": r.metrics[k])
        ax.errorbar(x, m, yerr=s, marker="o", capsize=3)
        ax.set_title(f"{conv.upper()} {label}", fontsize=9)
        ax.grid(True, alpha=0.3)
        if param == "refine.k":
            ax.set_xscale("log", base=2)
    n_seeds = len({r.seed for r in rows})
    for ax in axes[1]:
        ax.set_xlabel(f"{param} (mean ± std over {n_seeds} seed{'s' if n_seeds > 1 else ''})")
    fig.tight_layout()
    return _save(fig, path)


def plot_frequency(rows: Sequence[AblationRow], path: Path, d: float | None) -> Path:
    """Refined primitive frequency vs the ablated value (one line per primitive) with the warmstart rate 1 - d."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    param = rows[0].param
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    for name in rows[0].refined_freq:
        x, m, s = _by_value(rows, lambda r, n=name: r.refined_freq[n])
        ax.errorbar(x, m, yerr=s, marker="o", capsize=2, label=name)
    if param == "refine.k":
        ax.axhline(1.0 - float(d), color="k", ls="--", lw=1, label="warmstart 1 - d")
        ax.set_xscale("log", base=2)
    else:
        xs = np.array(sorted({r.value for r in rows}), dtype=np.float64)
        ax.plot(xs, 1.0 - xs, "k--", lw=1, label="warmstart 1 - d")
    ax.set_ylim(0, 1)
    ax.set_xlabel(param)
    ax.set_ylabel("refined frequency")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def fit_scaling(rows: Sequence[AblationRow], out: Path, y_col: str = DEFAULT_FIT_COL,
                n_boot: int = 2000) -> tuple[dict[str, Any] | None, str, Path | None]:
    """Fit ``y = (a/K)^b + c`` to ``y_col`` over the rows and plot it; never raises on a failed fit.

    Returns:
        ``(fit dict with y_col, "", plot path)`` or ``(None, reason, None)`` when the fit is impossible.
    """
    from rbencore_nav.metrics.scaling import fit_k_scaling

    if y_col not in METRIC_COLUMNS:
        raise ValueError(f"fit column {y_col!r} is not a metric column; valid: {', '.join(METRIC_COLUMNS)}")
    k = [float(r.value) for r in rows]
    y = [r.metrics[y_col] for r in rows]
    n_k = len(set(k))
    if n_k < 3:
        return None, f"scaling fit skipped: {n_k} distinct K (need >= 3)", None
    try:
        fit = fit_k_scaling(k, y, n_boot=n_boot, seed=0)
        from rbencore_nav.viz.scaling import plot_scaling

        fig, _ = plot_scaling(fit, k, y, y_label=y_col)
        path = _save(fig, out / "k_scaling.png")
    except (ValueError, RuntimeError, FloatingPointError, np.linalg.LinAlgError) as exc:
        log.warning("scaling fit of %s skipped: %s", y_col, exc)
        return None, f"scaling fit skipped: {exc}", None
    return {**fit.to_dict(), "formula": fit.formula(), "y_col": y_col}, "", path


# ------------------------------------------------------------------------------------------ entry point


def run_ablation(cfg: RecipeConfig, out_dir: str | Path, *, param: str, values: Sequence[Any],
                 seeds: Sequence[int] = (0,), data_root: str | Path | None = None,
                 fit_col: str = DEFAULT_FIT_COL, n_boot: int = 2000) -> AblationReport:
    """Run the recipe once per (value, seed) of ``param`` and tabulate, plot and (for K) fit the results.

    Args:
        cfg: The base recipe (driving domain; its seed prepares the data and the tiny base checkpoint).
        out_dir: Ablation folder (run folders, CSV, JSON, plots); re-running resumes.
        param: ``refine.k`` or ``warmstart.d``.
        values: Values of ``param`` (K: integers >= 1; d: in [0, 1]); distinct.
        seeds: Recipe seeds; each (value, seed) is a separate run.
        data_root: Where data and the tiny base are cached (default: ``out_dir``).
        fit_col: Metric column the K-scaling law is fitted to (default ``uniad_col_avg``, percent).
        n_boot: Bootstrap resamples of the fit's CI (used only when K values repeat, i.e. several seeds).

    Returns:
        The :class:`AblationReport` (also written to ``out_dir/ablation.json``).

    Raises:
        ValueError: Unsupported ``param``, bad values/seeds, a non-driving recipe or no evaluation data.
    """
    from rbencore_nav.recipe.base import resolve_base
    from rbencore_nav.recipe.data import prepare_data

    vals, seed_list = _check_values(param, values), _check_seeds(seeds)
    if fit_col not in METRIC_COLUMNS:
        raise ValueError(f"fit column {fit_col!r} is not a metric column; valid: {', '.join(METRIC_COLUMNS)}")
    if cfg.data.domain != "driving":
        raise ValueError(f"ablate evaluates open-loop planning (UniAD/ST-P3); data.domain {cfg.data.domain!r} "
                         "is not supported")
    out = Path(out_dir)
    root = Path(data_root) if data_root is not None else out
    data = prepare_data(cfg, root)
    if not data.val or not data.eval_gt:
        raise ValueError(f"ablate needs evaluation data (data.val and data.eval_gt); source {data.source!r} has "
                         f"{len(data.val)} val demonstrations and eval_gt={data.eval_gt!r}")
    base = resolve_base(cfg, root, data.train, data.types)
    rows = [_run_point(dataclasses.replace(cfg, seed=s), param, v, out, data, base)
            for s in seed_list for v in vals]
    return _write_outputs(cfg, param, rows, out, fit_col, n_boot, {"values": vals, "seeds": seed_list})


def _write_outputs(cfg: RecipeConfig, param: str, rows: list[AblationRow], out: Path, fit_col: str, n_boot: int,
                   spec: dict[str, Any]) -> AblationReport:
    col = SUPPORTED[param]
    files = [atomic_write_text(out / "ablation.csv", rows_csv(rows))]
    files.append(plot_metrics(rows, out / f"metrics_vs_{col}.png"))
    files.append(plot_frequency(rows, out / f"primitive_freq_vs_{col}.png", cfg.warmstart.d))
    fit, note = None, ""
    if param == "refine.k":
        fit, note, plot = fit_scaling(rows, out, fit_col, n_boot)
        if plot is not None:
            files.append(plot)
        elif note:
            log.warning("%s", note)
    files.append(out / "ablation.json")
    report = AblationReport(param=param, rows=tuple(rows), fit=fit, fit_note=note,
                            files=tuple(str(f) for f in files), config=cfg.to_dict())
    resolved = {"param": param, **spec, "fit_col": fit_col, "recipe": cfg.to_dict()}
    atomic_write_json(out / "ablation.json", {**report.to_dict(), "ablation": resolved, "env": env_block(resolved)})
    return report
