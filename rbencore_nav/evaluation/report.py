"""The :class:`EvalReport` record (one metric on one prediction set), its :class:`EvalCounts`, the flat
per-(prediction, metric) record and the :class:`EvalOptions` every family evaluator takes.

The counting rules are in :mod:`rbencore_nav.evaluation.planning`'s docstring; the flat record is documented in
``docs/metrics.md`` ("The flat record").
"""

from __future__ import annotations

import math
import re
from collections.abc import Collection, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from rbencore_nav.metrics.registry import MetricFamily, MetricSpec, Quantity, as_specs, get_metric


@dataclass(frozen=True)
class EvalOptions:
    """How a family evaluator loads and counts (every family takes the same options).

    Attributes:
        allow_pickle: Allow pickle inputs (planning reference files; unpickling can run code).
        allow_missing: Count GT rows without a prediction (``n_missing``) instead of failing.
        exclude_fallback: Planning: leave fallback rows (answers that did not parse) unscored, counted as
            ``n_invalid`` (the "parsed only" view); NaviTrace has no fallback rows.
        split: NaviTrace dataset split (``None``: every split).
        sample_ids: The GT rows to score (``None``: all): planning tokens (in that order), NaviTrace scenarios
            (see :mod:`rbencore_nav.evaluation.navitrace`). A list: a bare string is refused.
    """

    allow_pickle: bool = False
    allow_missing: bool = False
    exclude_fallback: bool = False
    split: str | None = "validation"
    sample_ids: Collection[str] | None = None


DEFAULT_OPTIONS = EvalOptions()


@dataclass(frozen=True)
class EvalCounts:
    """How many rows an evaluation saw and scored (rules: :mod:`rbencore_nav.evaluation.planning`).

    Attributes:
        n_samples: GT rows (planning: tokens; NaviTrace: (sample, embodiment) pairs).
        n_valid: Rows scored.
        n_invalid: Rows with a prediction that could not be scored.
        n_missing: GT rows without a prediction (only with ``allow_missing``).
        n_fallback: Scored rows whose prediction is a fallback for an answer that did not parse (planning; None
            for NaviTrace, which has no fallback rows).
        n_extra: Predictions for rows the GT does not have.
        n_gt_collision: Planning: scored samples whose GT collides (None for NaviTrace or when nothing scored).
        n_masked_steps: Planning: (sample, step) pairs masked out by the GT (None as above).
        n_scenarios: NaviTrace: distinct scenarios scored (None for planning).
    """

    n_samples: int
    n_valid: int
    n_invalid: int
    n_missing: int
    n_fallback: int | None = 0
    n_extra: int = 0
    n_gt_collision: int | None = None
    n_masked_steps: int | None = None
    n_scenarios: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Every count by name (``n_fallback`` only for planning, ``n_scenarios`` only for NaviTrace)."""
        out = asdict(self)
        for key in ("n_fallback", "n_scenarios"):
            if out[key] is None:
                del out[key]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalCounts:
        """Inverse of :meth:`to_dict` (absent optional counts take their defaults)."""
        names = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in data.items() if k in names}
        kw.setdefault("n_fallback", None)
        return cls(**kw)


@dataclass(frozen=True)
class EvalReport:
    """The result of one metric on one prediction set.

    Attributes:
        spec: The registered metric (name, family, preset, version).
        pred_name: Name of the prediction set (``--pred NAME=FILE``; the file stem by default).
        result: The family's result record (``spec.family.result_type``: ``PlanningResult`` without per-sample
            arrays, or ``NaviTraceSummary``); None when no row could be scored (planning).
        counts: The :class:`EvalCounts`.
        rows: One dict per GT row, keys = ``columns`` (the per-sample CSV).
        columns: Per-sample CSV columns.
        inputs: Resolved prediction and GT paths.
        notes: Everything worth knowing about how the numbers were obtained (loader quirks, fallbacks).
    """

    spec: MetricSpec
    pred_name: str
    result: Any
    counts: EvalCounts
    rows: tuple[Mapping[str, Any], ...] = field(repr=False, default=())
    columns: tuple[str, ...] = ()
    inputs: Mapping[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def metric(self) -> str:
        """The metric preset name (``uniad``, ``stp3``, ``navitrace``, ...)."""
        return self.spec.name

    @property
    def kind(self) -> str:
        """The metric family name (``planning`` / ``navitrace``)."""
        return self.spec.kind

    @property
    def invalid_fraction(self) -> float:
        """``(n_invalid + n_fallback) / (n_samples - n_missing)``: the share of the predicted rows whose number is
        not the model's own answer (1.0 when no row has a prediction). Missing rows are counted apart
        (:attr:`missing_fraction`)."""
        c = self.counts
        n = c.n_samples - c.n_missing
        return (c.n_invalid + (c.n_fallback or 0)) / n if n > 0 else 1.0

    @property
    def missing_fraction(self) -> float:
        """``n_missing / n_samples``: the GT rows without a prediction (only non-zero under ``--allow-missing``;
        1.0 for an empty GT)."""
        n = self.counts.n_samples
        return self.counts.n_missing / n if n else 1.0

    def quantities(self) -> list[Quantity]:
        """The reported numbers with their units (``spec.family.quantities``)."""
        return self.spec.family.quantities(self.result, self.spec.preset)

    def value(self, quantity: str, group: str) -> float | None:
        """One reported number, e.g. ``value("l2", "avg")`` or ``value("score", "overall")`` (None: undefined).

        Raises:
            KeyError: The family reports no such quantity / group.
        """
        for q in self.quantities():
            if (q.quantity, q.group) == (quantity, group):
                return q.value
        raise KeyError(f"{self.metric}: no quantity {quantity!r} for group {group!r}")

    def record(self) -> dict[str, Any]:
        """The flat record of this (prediction, metric): identification, counts, fractions and every reported
        number as ``<quantity>_<group>`` (``docs/metrics.md``, "The flat record")."""
        rec: dict[str, Any] = {"prediction": self.pred_name, "metric": self.metric, "kind": self.kind,
                               "metric_version": self.spec.version, **asdict(self.counts),
                               "invalid_fraction": self.invalid_fraction, "missing_fraction": self.missing_fraction}
        for q in self.quantities():
            rec[f"{q.quantity}_{record_key(q.group)}"] = q.value
        return rec

    def summary_dict(self) -> dict[str, Any]:
        """The result as JSON-ready data without the per-sample arrays and without the preset parameters (those
        are in :meth:`MetricSpec.to_dict`); ``{"l2": None, "collision": None}``-style Nones when nothing scored."""
        if self.result is None:
            return {q.quantity: None for q in self.quantities()}
        out = self.result.to_dict()
        out.pop("per_sample", None)
        if isinstance(out.get("preset"), Mapping):  # the parameters: MetricSpec.to_dict holds them
            out.pop("preset")
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (without the per-sample rows, which go to the CSV); :meth:`from_dict` reads it back."""
        return {"metric": self.metric, "kind": self.kind, "pred_name": self.pred_name,
                "metric_version": self.spec.version, "spec": self.spec.to_dict(), "counts": self.counts.to_dict(),
                "invalid_fraction": self.invalid_fraction, "missing_fraction": self.missing_fraction,
                "summary": self.summary_dict(), "inputs": dict(self.inputs), "notes": list(self.notes)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalReport:
        """A report from :meth:`to_dict` (or a ``summary.json`` result), without its per-sample rows; the spec is
        the registered metric of the same name.

        Raises:
            KeyError / ValueError: Not a report dict of a registered metric.
        """
        spec = get_metric(data["metric"])
        summary = data.get("summary") or {}
        result = None
        if any(v is not None for v in summary.values()):
            result = spec.family.result_type.from_dict({"preset": spec.preset.to_dict(), **summary})
        return cls(spec, str(data["pred_name"]), result, EvalCounts.from_dict(data["counts"]),
                   inputs=dict(data.get("inputs") or {}), notes=tuple(data.get("notes") or ()))


def family_specs(specs: Any, family: MetricFamily, preds: Any) -> list[MetricSpec]:
    """The checks every family evaluator starts with: ``specs`` resolved (a list; a bare string is refused), all of
    ``family``, and ``preds`` a ``{name: predictions}`` mapping.

    Raises:
        TypeError: ``specs`` is a bare string, or ``preds`` is not a mapping.
        ValueError: A spec of another family.
    """
    resolved = as_specs(specs, "specs")
    wrong = [s.name for s in resolved if s.family is not family]
    if wrong:
        raise ValueError(f"metrics {wrong} are not {family.name} metrics")
    if not isinstance(preds, Mapping):
        raise TypeError(f"preds: expected {{name: predictions}}, got {type(preds).__name__}")
    return resolved


def record_key(group: str) -> str:
    """A group name as a record-key suffix: lower case, runs of other characters than ``[a-z0-9.]`` as ``_``
    (``Legged Robot`` -> ``legged_robot``; ``1s`` stays ``1s``)."""
    return re.sub(r"[^a-z0-9.]+", "_", group.lower()).strip("_")


def clean_float(value: Any) -> Any:
    """A non-finite float as None (JSON has no NaN); anything else unchanged."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def group_by_metric(reports: Iterable[EvalReport]) -> dict[str, list[EvalReport]]:
    """Reports grouped by metric name, in first-seen order."""
    out: dict[str, list[EvalReport]] = {}
    for r in reports:
        out.setdefault(r.metric, []).append(r)
    return out
