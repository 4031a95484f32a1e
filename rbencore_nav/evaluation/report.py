"""The :class:`EvalReport` record (one metric on one prediction file) and the helpers shared by its producers.

The counting rules are in :mod:`rbencore_nav.evaluation.planning`'s docstring.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from rbencore_nav.metrics.registry import MetricSpec, get_metric


@dataclass(frozen=True)
class EvalReport:
    """The result of one metric on one prediction file.

    Attributes:
        metric: Metric preset name (``uniad``, ``stp3``, ``navitrace``, ...).
        kind: ``"planning"`` or ``"navitrace"``.
        pred_name: Name of the prediction set (``--pred NAME=FILE``; the file stem by default).
        spec: ``MetricSpec.to_dict()``: name, kind, version, description and every preset parameter.
        summary: Aggregates (planning: ``PlanningResult.to_dict()`` without per-sample arrays; NaviTrace:
            ``NaviTraceSummary.to_dict()``).
        counts: ``n_samples, n_valid, n_invalid, n_missing, n_fallback, n_extra, n_gt_collision,
            n_masked_steps`` (the last two are None for NaviTrace; ``n_fallback`` counts scored rows whose prediction
            is a fallback for an answer that did not parse).
        rows: One dict per GT row, keys = ``columns``.
        columns: Per-sample CSV columns.
        inputs: Resolved prediction and GT paths.
        notes: Everything worth knowing about how the numbers were obtained (loader quirks, fallbacks).
    """

    metric: str
    kind: str
    pred_name: str
    spec: Mapping[str, Any]
    summary: Mapping[str, Any]
    counts: Mapping[str, Any]
    rows: tuple[Mapping[str, Any], ...] = field(repr=False)
    columns: tuple[str, ...] = ()
    inputs: Mapping[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def invalid_fraction(self) -> float:
        """``(n_invalid + n_fallback) / (n_samples - n_missing)``: the share of the predicted rows whose number is
        not the model's own answer (1.0 when no row has a prediction). Missing rows are counted apart
        (:attr:`missing_fraction`)."""
        n = int(self.counts["n_samples"]) - int(self.counts["n_missing"])
        bad = int(self.counts["n_invalid"]) + int(self.counts.get("n_fallback", 0))
        return bad / n if n > 0 else 1.0

    @property
    def missing_fraction(self) -> float:
        """``n_missing / n_samples``: the GT rows without a prediction (only non-zero under ``--allow-missing``;
        1.0 for an empty GT)."""
        n = int(self.counts["n_samples"])
        return int(self.counts["n_missing"]) / n if n else 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (without the per-sample rows, which go to the CSV)."""
        return {"metric": self.metric, "kind": self.kind, "pred_name": self.pred_name,
                "metric_version": self.spec.get("version"), "spec": dict(self.spec), "counts": dict(self.counts),
                "invalid_fraction": self.invalid_fraction, "missing_fraction": self.missing_fraction,
                "summary": dict(self.summary),
                "inputs": dict(self.inputs), "notes": list(self.notes)}


def resolve_metric(spec: str | MetricSpec, kind: str) -> MetricSpec:
    """The registered spec for ``spec``; ``ValueError`` when it is not a metric of ``kind``."""
    spec = get_metric(spec) if isinstance(spec, str) else spec
    if spec.kind != kind:
        raise ValueError(f"metric {spec.name!r} is a {spec.kind!r} metric, not {kind!r}")
    return spec


def group_by_metric(reports: Iterable[EvalReport]) -> dict[str, list[EvalReport]]:
    """Reports grouped by metric name, in first-seen order."""
    out: dict[str, list[EvalReport]] = {}
    for r in reports:
        out.setdefault(r.metric, []).append(r)
    return out
