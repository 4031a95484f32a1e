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

Entry point: :func:`evaluate_planning_sets` (bound as the planning family's evaluator; ``rbencore_nav.api.evaluate``,
``rbencore-nav eval``, the demo and the studies all score through it).

Outputs (:func:`rbencore_nav.evaluation.results.write_results`, all staged in a temporary folder and moved into place together):
``summary.json`` (every report's metric preset + parameters + version, counts, aggregates, notes; the
resolved config; the ``env`` block with package versions, git SHA and a config hash that leaves out output
locations), ``summary.csv`` (tidy: one row per metric x method x group x horizon x quantity, see
:mod:`rbencore_nav.evaluation.results`), ``summary.md`` (the tables as markdown) and one
``per_sample_<metric>_<pred>.csv`` per report (``sample_id``, ``valid``, metric columns, ``error``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Any

import numpy as np

from rbencore_nav.evaluation.gt_bundle import PlanningGT
from rbencore_nav.evaluation.predictions import (
    PlanningAlignment,
    PlanningPredictions,
    align_planning,
    load_planning_predictions,
    planning_predictions_from,
)
from rbencore_nav.evaluation.reference_files import load_planning_gt
from rbencore_nav.evaluation.report import DEFAULT_OPTIONS, EvalCounts, EvalOptions, EvalReport, family_specs
from rbencore_nav.evaluation.results import planning_summary_rows
from rbencore_nav.evaluation.tables import planning_table
from rbencore_nav.metrics.planning.scoring import PLANNING, PlanningResult, evaluate_planning
from rbencore_nav.metrics.registry import Evaluation, MetricSpec, as_list, bind_evaluation

logger = logging.getLogger(__name__)


def evaluate_planning_sets(specs: Sequence[str | MetricSpec], preds: Mapping[str, Any], gt: Any,
                           options: EvalOptions = DEFAULT_OPTIONS) -> list[EvalReport]:
    """Score planning prediction sets with planning presets; the GT is loaded once.

    Args:
        specs: Planning metric names or specs (a list: a bare string is refused).
        preds: ``{name: predictions}``; each is a file (``.json`` / ``.jsonl`` / ``.pkl``, see
            :mod:`rbencore_nav.evaluation.predictions`), loaded :class:`PlanningPredictions`, a
            ``{token: (6, 2) array}`` dict or an ``(N, 6, 2)`` array in GT token order.
        gt: GT bundle folder, reference folder, or a loaded :class:`PlanningGT`.
        options: ``allow_pickle``, ``allow_missing``, ``exclude_fallback``; ``sample_ids`` scores only those GT
            tokens, in that order (``split`` is NaviTrace's).

    Returns:
        One :class:`EvalReport` per (spec, prediction set), specs outer.

    Raises:
        TypeError: ``specs`` is a string, or ``preds`` is not a mapping.
        ValueError: A spec is not a planning metric; malformed inputs (named by file / token / field).
    """
    resolved = family_specs(specs, PLANNING, preds)
    gt_data = load_planning_sets_gt(gt, options)
    loaded = {name: _predictions(value, gt_data, str(name), options) for name, value in preds.items()}
    return [_report(s, p, gt_data, name, options) for s in resolved for name, p in loaded.items()]


def load_planning_sets_gt(gt: Any, options: EvalOptions = DEFAULT_OPTIONS) -> PlanningGT:
    """The planning GT of ``gt`` (a folder, or a loaded :class:`PlanningGT` passed through), restricted to
    ``options.sample_ids`` in that order (``ValueError`` naming the tokens the GT lacks)."""
    gt_data = gt if isinstance(gt, PlanningGT) else load_planning_gt(gt, allow_pickle=options.allow_pickle)
    if options.sample_ids is not None:
        ids = tuple(as_list(options.sample_ids, "sample_ids"))
        if ids != gt_data.tokens:
            gt_data = gt_data.subset(ids)
    return gt_data


def _predictions(value: Any, gt: PlanningGT, name: str, options: EvalOptions) -> PlanningPredictions:
    if isinstance(value, PlanningPredictions):
        return value
    if isinstance(value, (str, PathLike)):
        return load_planning_predictions(value, allow_pickle=options.allow_pickle)
    return planning_predictions_from(value, gt.tokens, f"predictions {name!r}")


def planning_occupancy(spec: MetricSpec, gt: PlanningGT) -> tuple[np.ndarray, str | None]:
    """The GT occupancy for the preset's class set, and a note when the vehicle-only grid stands in."""
    classes = getattr(spec.preset, "occupancy_classes", ())
    return gt.occupancy("vehicle+pedestrian" if "pedestrian" in classes else "vehicle")


def _report(spec: MetricSpec, preds: PlanningPredictions, gt: PlanningGT, name: str, options: EvalOptions
            ) -> EvalReport:
    """One preset on one loaded prediction set. Fallback rows (answers that did not parse, replaced by the
    predictor's fallback plan) are scored and counted in ``n_fallback``; with ``exclude_fallback`` they are not
    scored (``n_invalid``) -- the "parsed only" view."""
    exclude = options.exclude_fallback
    n_fallback = 0 if exclude else sum(t in preds.fallback for t in gt.tokens)
    al = align_planning(gt, preds, allow_missing=options.allow_missing, exclude_fallback=exclude)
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
    counts = EvalCounts(len(gt), int(al.index.size), len(al.invalid), len(al.missing), n_fallback, len(al.extra),
                        None if result is None else int(result.n_gt_collision),
                        None if result is None else int(result.n_masked_steps))
    summary = None if result is None else _without_per_sample(result)
    return EvalReport(spec, name, summary, counts, tuple(rows), columns,
                      {"pred": preds.path, "gt": gt.path, "gt_source": gt.source, "pred_format": preds.fmt},
                      tuple(notes))


def _without_per_sample(result: PlanningResult) -> PlanningResult:
    from dataclasses import replace

    return replace(result, per_sample=None)


def _step_labels(spec: MetricSpec) -> list[str]:
    p = spec.preset
    return [f"{(t + 1) * p.dt:g}s" for t in range(p.horizon)]


def _planning_rows(spec: MetricSpec, gt: PlanningGT, al: PlanningAlignment, result: PlanningResult | None,
                   fallback: frozenset[str]) -> tuple[tuple[str, ...], list[dict]]:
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
        if j is None or result is None or result.per_sample is None:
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


bind_evaluation(PLANNING, Evaluation(evaluate_planning_sets, planning_table, planning_summary_rows,
                                     load_planning_sets_gt))
