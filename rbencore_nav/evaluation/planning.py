"""Evaluation plumbing: files in, :class:`EvalReport` out, plus result writing and table rendering.

The metric maths lives in :mod:`rbencore_nav.metrics.planning.scoring` and :mod:`rbencore_nav.metrics.navitrace.scoring`;
this module only loads inputs (:mod:`rbencore_nav.evaluation.reference_files`,
:mod:`rbencore_nav.evaluation.predictions`), calls them, counts and writes. Conventions: ``docs/metrics.md``.

Counting rules (both kinds):

* ``n_samples``: rows the GT defines (planning: GT tokens; NaviTrace: (sample, embodiment) pairs).
* ``n_valid``: rows that were scored; ``n_invalid``: rows with a prediction that could not be scored
  (parse failure, non-finite, off-image, ...); ``n_missing``: rows without any prediction (only possible with
  ``allow_missing``, otherwise loading fails); ``n_extra``: predictions for rows the GT does not have.
* Planning tables are computed over the ``n_valid`` scored tokens only (every rate divides by that number);
  invalid and missing tokens are excluded and their counts are printed beside the table. NaviTrace invalid and
  missing rows are NaN rows, dropped from every mean as in the reference, and counted.
* ``invalid_fraction = (n_invalid + n_fallback) / (n_samples - n_missing)`` is what ``eval --max-invalid-frac``
  checks; ``missing_fraction = n_missing / n_samples`` is what ``eval --max-missing-frac`` checks.
* NaviTrace ``sample_ids`` restricts the GT to those scenarios (e.g. a held-out subset of the validation
  split): every row of a selected sample counts as above, unselected samples are not GT rows at all (their
  predictions count in ``n_extra``). Unlike ``allow_missing`` this keeps ``n_missing`` honest.

Outputs (:func:`write_results`, all staged in a temporary folder and moved into place together):
``summary.json`` (every report's metric preset + parameters + version, counts, aggregates, notes; the
resolved config; the ``env`` block with package versions, git SHA and a config hash that leaves out output
locations), ``summary.csv`` (tidy: one row per metric x method x group x horizon x quantity, see
:mod:`rbencore_nav.evaluation.results`), ``summary.md`` (the tables as markdown) and one
``per_sample_<metric>_<pred>.csv`` per report (``sample_id``, ``valid``, metric columns, ``error``).
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.evaluation.gt_bundle import PlanningGT
from rbencore_nav.evaluation.navitrace import evaluate_navitrace_many
from rbencore_nav.evaluation.predictions import PlanningPredictions, align_planning, load_planning_predictions
from rbencore_nav.evaluation.reference_files import load_planning_gt
from rbencore_nav.evaluation.report import EvalReport, resolve_metric
from rbencore_nav.metrics.registry import MetricSpec, get_metric

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- planning


def evaluate_planning_files(spec: str | MetricSpec, pred_path: str | Path, gt_path: str | Path, *,
                            allow_pickle: bool = False, allow_missing: bool = False, name: str | None = None,
                            gt: PlanningGT | None = None) -> EvalReport:
    """Score one planning prediction file against a GT bundle or reference folder.

    Args:
        spec: Planning metric name or spec (``uniad``, ``stp3``, ...).
        pred_path: Predictions (``.json`` / ``.jsonl`` / ``.pkl``; see :mod:`rbencore_nav.evaluation.predictions`).
        gt_path: GT bundle folder or reference folder.
        allow_pickle: Allow pickle inputs (they can run code).
        allow_missing: Count GT tokens without a prediction instead of failing.
        name: Prediction-set name (default: the file stem).
        gt: Already loaded GT for ``gt_path`` (skips re-loading when scoring several files).

    Returns:
        The :class:`EvalReport`.
    """
    gt = gt if gt is not None else load_planning_gt(gt_path, allow_pickle=allow_pickle)
    preds = load_planning_predictions(pred_path, allow_pickle=allow_pickle)
    return evaluate_planning_data(spec, preds, gt, allow_missing=allow_missing, name=name or Path(pred_path).stem)


def planning_occupancy(spec: MetricSpec, gt: PlanningGT) -> tuple[np.ndarray, str | None]:
    """The GT occupancy for the preset's class set, and a note when the vehicle-only grid stands in."""
    classes = getattr(spec.preset, "occupancy_classes", ())
    return gt.occupancy("vehicle+pedestrian" if "pedestrian" in classes else "vehicle")


def evaluate_planning_data(spec: str | MetricSpec, preds: PlanningPredictions, gt: PlanningGT, *,
                           allow_missing: bool = False, name: str = "pred", exclude_fallback: bool = False
                           ) -> EvalReport:
    """Score loaded planning predictions (see :func:`evaluate_planning_files`).

    Fallback rows (answers that did not parse, replaced by the predictor's fallback plan) are scored and counted in
    ``n_fallback``; with ``exclude_fallback`` they are not scored (``n_invalid``) -- the "parsed only" view.
    """
    from rbencore_nav.metrics.planning.scoring import evaluate_planning

    spec = resolve_metric(spec, "planning")
    n_fallback = 0 if exclude_fallback else sum(t in preds.fallback for t in gt.tokens)
    al = align_planning(gt, preds, allow_missing=allow_missing, exclude_fallback=exclude_fallback)
    occ, occ_note = planning_occupancy(spec, gt)
    notes = list(gt.notes) + list(preds.notes) + ([occ_note] if occ_note else [])
    result = None
    if al.index.size:
        full = al.index.size == len(gt)  # avoid copying the (N, 6, 200, 200) grid when every token is scored
        sel = (lambda a: a) if full else (lambda a: a[al.index])
        result = evaluate_planning(al.pred, sel(gt.traj), sel(gt.mask), sel(occ), convention=spec.preset,
                                   per_sample=True)
    else:
        notes.append("no token could be scored; aggregates are undefined")
    columns, rows = _planning_rows(spec, gt, al, result, preds.fallback)
    counts = {"n_samples": len(gt), "n_valid": int(al.index.size), "n_invalid": len(al.invalid),
              "n_missing": len(al.missing), "n_fallback": n_fallback, "n_extra": len(al.extra),
              "n_gt_collision": None if result is None else int(result.n_gt_collision),
              "n_masked_steps": None if result is None else int(result.n_masked_steps)}
    summary = _planning_summary(result)
    return EvalReport(spec.name, "planning", name, spec.to_dict(), summary, counts, tuple(rows), columns,
                      {"pred": preds.path, "gt": gt.path, "gt_source": gt.source, "pred_format": preds.fmt},
                      tuple(notes))


def _planning_summary(result: Any) -> dict[str, Any]:
    if result is None:
        return {"l2": None, "collision": None}
    out = result.to_dict()
    out.pop("per_sample", None)
    return out


def _step_labels(spec: MetricSpec) -> list[str]:
    p = spec.preset
    return [f"{(t + 1) * p.dt:g}s" for t in range(p.horizon)]


def _planning_rows(spec: MetricSpec, gt: PlanningGT, al: Any, result: Any, fallback: frozenset[str]
                   ) -> tuple[tuple[str, ...], list[dict]]:
    labels = _step_labels(spec)
    metric_cols = [f"{m}_{lab}" for m in ("l2", "col", "gt_col") for lab in labels]
    columns = ("sample_id", "valid", "fallback", *metric_cols, "n_masked_steps", "error")
    scored = {int(i): j for j, i in enumerate(al.index)}
    missing = set(al.missing)
    rows = []
    for i, tok in enumerate(gt.tokens):
        row: dict[str, Any] = {c: "" for c in columns}
        row["sample_id"] = tok
        j = scored.get(i)
        if j is None:
            row["valid"] = False
            row["error"] = "missing prediction" if tok in missing else al.invalid.get(tok, "invalid")
            rows.append(row)
            continue
        ps = result.per_sample
        row["valid"] = True
        row["fallback"] = tok in fallback
        for t, lab in enumerate(labels):
            row[f"l2_{lab}"] = float(ps.l2[j, t])
            row[f"col_{lab}"] = int(ps.collision[j, t])
            row[f"gt_col_{lab}"] = int(ps.gt_collision[j, t])
        row["n_masked_steps"] = int(ps.masked[j].sum())
        rows.append(row)
    return columns, rows


# --------------------------------------------------------------------------------------------- NaviTrace

# --------------------------------------------------------------------------------------------- run + write


def run_eval(metric_names: Sequence[str], *, pred: Sequence[tuple[str, str | Path]] = (),
             gt: str | Path | None = None, nav_pred: Sequence[tuple[str, str | Path]] = (),
             nav_gt: str | Path | None = None, allow_pickle: bool = False, allow_missing: bool = False,
             split: str | None = "validation", sample_ids: Collection[str] | None = None) -> list[EvalReport]:
    """Evaluate every requested metric on every matching prediction set.

    Args:
        metric_names: Registered metric names; planning ones use ``pred``/``gt``, NaviTrace ones
            ``nav_pred``/``nav_gt``.
        pred: ``[(name, path)]`` planning prediction files.
        gt: Planning GT bundle or reference folder (loaded once for all planning metrics and files).
        nav_pred: ``[(name, path)]`` NaviTrace prediction JSONL files.
        nav_gt: NaviTrace parquet folder or file.
        allow_pickle: Allow pickle inputs.
        allow_missing: Count missing predictions instead of failing.
        split: NaviTrace split.
        sample_ids: NaviTrace scenarios to score (``None``: all; see :func:`evaluate_navitrace_many`).

    Returns:
        Reports in metric order, then prediction order.
    """
    specs = [get_metric(m) for m in metric_names]
    planning = [s for s in specs if s.kind == "planning"]
    nav = [s for s in specs if s.kind == "navitrace"]
    for kind, sel, p, g in (("planning", planning, pred, gt), ("navitrace", nav, nav_pred, nav_gt)):
        if sel and (not p or g is None):
            raise ValueError(f"{kind} metrics {[s.name for s in sel]} need prediction files and a GT path")
    reports: list[EvalReport] = []
    if planning:
        gt_data = load_planning_gt(gt, allow_pickle=allow_pickle)
        loaded = [(n, load_planning_predictions(path, allow_pickle=allow_pickle)) for n, path in pred]
        for s in planning:
            reports += [evaluate_planning_data(s, lp, gt_data, allow_missing=allow_missing, name=n) for n, lp in loaded]
    if nav:
        nav_reports = evaluate_navitrace_many(nav, dict(nav_pred), nav_gt, allow_missing=allow_missing, split=split,
                                              sample_ids=sample_ids)
        reports += nav_reports
    order = {s.name: i for i, s in enumerate(specs)}
    return sorted(reports, key=lambda r: order[r.metric])
