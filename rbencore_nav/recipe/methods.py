"""The methods a driving table compares: which trained run answers in which mode, and how its answers are scored.

One table serves the demo (:mod:`rbencore_nav.recipe.demo`), the miniature and the ablation studies
(:mod:`rbencore_nav.recipe.study`): the paper's baselines of Sec. V beside R&B-EnCoRe, each a trained run (or the
base checkpoint) predicted in one mode of :data:`rbencore_nav.recipe.predict.MODES`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav.recipe.config import RecipeConfig

RBE = "R&B-EnCoRe"


@dataclass(frozen=True)
class Method:
    """One row of a driving table: a trained run predicted in one mode.

    Attributes:
        label: The row label.
        run: The stage whose run answers (``zeroshot``: the base checkpoint, not a trained stage).
        mode: The prediction mode (:data:`rbencore_nav.recipe.predict.MODES`).
    """

    label: str
    run: str
    mode: str


# The random-primitives baseline is the warm-started prior itself (paper Sec. V); the zero-shot baseline is the base
# checkpoint without adapter (run "zeroshot" is not a trained stage).
METHODS = (Method("Zero-shot (base, native CoT)", "zeroshot", "zeroshot"),
           Method("No reasoning", "noreason", "noreason"), Method("All primitives", "all", "reason"),
           Method("All primitives + no-reasoning post-training, forced", "all_noreason", "forced"),
           Method("Random primitives", "warmstart", "reason"), Method(RBE, "bootstrap", "reason"),
           Method("R&B-EnCoRe, action forcing", "bootstrap", "forced"))
BASELINE_RUNS = {"random": "warmstart"}
"""Baseline names of ``cfg.baselines`` whose run is another stage's (the random baseline is the warm start)."""


def method_enabled(m: Method, cfg: RecipeConfig) -> bool:
    """Whether method ``m`` runs under ``cfg`` (its baseline listed; action forcing of R&B-EnCoRe on)."""
    if m.run == "bootstrap":
        return m.mode != "forced" or bool(cfg.predict.action_forcing)
    listed = {BASELINE_RUNS.get(b, b) for b in cfg.baselines}
    return m.run in listed


@dataclass(frozen=True)
class MethodScores:
    """One method's predictions scored with the registered presets.

    Attributes:
        reports: ``{preset: EvalReport}`` on every row (fallbacks scored and counted), headline preset first.
        parsed: The headline preset's report on the answers that parsed only (fallbacks not scored).
    """

    reports: Mapping[str, Any]
    parsed: Any

    def to_dict(self) -> dict[str, Any]:
        """``{preset: EvalReport.to_dict(), "parsed": EvalReport.to_dict()}`` (what ``summary.json`` records)."""
        return {**{m: r.to_dict() for m, r in self.reports.items()}, "parsed": self.parsed.to_dict()}


def score_predictions(pred_file: Path, gt: Any, metrics: tuple[str, ...],
                      sample_ids: Sequence[str] | None = None) -> MethodScores:
    """Score one method's predictions with the registered presets, through the same evaluation as ``rbencore-nav
    eval`` (:func:`rbencore_nav.evaluation.evaluate.evaluate_reports`): every preset in ``metrics`` on all rows
    (fallbacks scored and counted), plus the headline preset (``metrics[0]``) on the answers that parsed only.

    Args:
        pred_file: A ``predictions.jsonl`` (planning: ``token``, ``trajectory``, ``parse_failed``; NaviTrace:
            ``sample_id``, ``embodiment``, ``trace``).
        gt: The GT source of the presets' family (e.g. a loaded, already subset
            :class:`~rbencore_nav.evaluation.gt_bundle.PlanningGT`, or a NaviTrace parquet folder).
        metrics: Registered presets of one family, headline first.
        sample_ids: The GT rows to score (``None``: every row of ``gt``).

    Returns:
        The :class:`MethodScores` (its reports keep their per-sample rows).
    """
    from rbencore_nav.evaluation.evaluate import evaluate_reports
    from rbencore_nav.evaluation.report import EvalOptions

    preds = {pred_file.parent.name: pred_file}
    reports = {r.metric: r for r in evaluate_reports(metrics, preds, gt, EvalOptions(sample_ids=sample_ids))}
    [parsed] = evaluate_reports(metrics[:1], preds, gt, EvalOptions(exclude_fallback=True, sample_ids=sample_ids))
    return MethodScores(reports, parsed)
