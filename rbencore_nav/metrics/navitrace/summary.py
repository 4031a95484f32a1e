"""NaviTrace result records (:class:`TraceScore`, :class:`NaviTraceRow`) and their aggregation.

Conventions: ``docs/metrics.md`` (NaviTrace score).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS, NaviTracePreset, get_preset

# ------------------------------------------------------------------------------------------------ records


@dataclass(frozen=True)
class TraceScore:
    """NaviTrace result of one (sample, embodiment) row.

    Attributes:
        score: Normalised score ``(3234.75 - cost) / 3234.75 * 100`` (100 = perfect; NaN when invalid).
        cost: Raw cost of the selected GT, ``dtw + fde + penalty`` (pixels + mask units; lower is better).
        dtw: DTW (pixels) against the selected GT.
        fde: Final-point distance (pixels) against the selected GT.
        penalty: Mean semantic penalty (0..800) against the selected GT.
        valid: True when ``score`` is finite.
        reason: ``""`` or why the row is invalid (``empty``, ``unparseable``, ``non_finite``, ``gt_off_image``,
            ``single_point``, ``off_image``, ``nan_cost``, ``out_of_range``).
        best_gt: Index of the selected GT (-1 when none was scored).
    """

    score: float
    cost: float
    dtw: float
    fde: float
    penalty: float
    valid: bool
    reason: str = ""
    best_gt: int = -1

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields; NaN values become null."""
        d = asdict(self)
        for k in ("score", "cost", "dtw", "fde", "penalty"):
            d[k] = None if not math.isfinite(d[k]) else float(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TraceScore:
        """Inverse of :meth:`to_dict` (null back to NaN)."""
        num = {k: math.nan if d.get(k) is None else float(d[k]) for k in ("score", "cost", "dtw", "fde", "penalty")}
        return cls(**num, valid=bool(d["valid"]), reason=str(d.get("reason", "")), best_gt=int(d.get("best_gt", -1)))


# -------------------------------------------------------------------------------------------- aggregation


@dataclass(frozen=True)
class NaviTraceRow:
    """One scored row: a (sample, embodiment) pair with its task categories.

    Attributes:
        sample_id: Dataset sample id.
        embodiment: One of :data:`EMBODIMENTS`.
        categories: The sample's task categories (a row counts once per listed category).
        result: Its :class:`TraceScore`.
    """

    sample_id: str
    embodiment: str
    categories: tuple[str, ...]
    result: TraceScore

    def to_dict(self) -> dict[str, Any]:
        """The row's keys and categories with the flattened :class:`TraceScore`."""
        return {"sample_id": self.sample_id, "embodiment": self.embodiment, "categories": list(self.categories),
                **self.result.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NaviTraceRow:
        """Inverse of :meth:`to_dict`."""
        return cls(str(d["sample_id"]), str(d["embodiment"]), tuple(d.get("categories", ())), TraceScore.from_dict(d))


@dataclass(frozen=True)
class GroupStats:
    """Mean score of a group of rows with its counts.

    Attributes:
        mean: Mean score over valid rows (NaN rows dropped, as the reference's pandas mean); NaN if none.
        n_rows: Rows in the group.
        n_valid: Rows with a finite score.
        n_invalid: ``n_rows - n_valid`` (the reference's "Invalid Predictions").
        penalized_mean: Mean with invalid rows scored ``invalid_score`` (None unless one was given).
    """

    mean: float
    n_rows: int
    n_valid: int
    n_invalid: int
    penalized_mean: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable stats; an undefined mean becomes null."""
        return {"mean": self.mean if math.isfinite(self.mean) else None, "n_rows": self.n_rows,
                "n_valid": self.n_valid, "n_invalid": self.n_invalid, "penalized_mean": self.penalized_mean}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroupStats:
        """Inverse of :meth:`to_dict`."""
        mean = math.nan if d.get("mean") is None else float(d["mean"])
        pm = d.get("penalized_mean")
        return cls(mean, int(d["n_rows"]), int(d["n_valid"]), int(d["n_invalid"]), None if pm is None else float(pm))


@dataclass(frozen=True)
class NaviTraceSummary:
    """Aggregated NaviTrace scores (the reference's "SCORE SUMMARY").

    Attributes:
        preset: Preset name.
        reference_commit: EVAL commit the preset is pinned to.
        overall: Stats over all rows.
        per_embodiment: Stats per embodiment (sorted by name).
        per_category: Stats per category after exploding each row's category list (sorted by name).
        invalid_score: The score used for ``penalized_mean`` (None: invalid rows dropped only).
    """

    preset: str
    reference_commit: str
    overall: GroupStats
    per_embodiment: dict[str, GroupStats]
    per_category: dict[str, GroupStats]
    invalid_score: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary, groups nested."""
        return {"preset": self.preset, "reference_commit": self.reference_commit, "invalid_score": self.invalid_score,
                "overall": self.overall.to_dict(),
                "per_embodiment": {k: v.to_dict() for k, v in self.per_embodiment.items()},
                "per_category": {k: v.to_dict() for k, v in self.per_category.items()}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NaviTraceSummary:
        """Inverse of :meth:`to_dict`."""
        return cls(str(d["preset"]), str(d["reference_commit"]), GroupStats.from_dict(d["overall"]),
                   {k: GroupStats.from_dict(v) for k, v in d["per_embodiment"].items()},
                   {k: GroupStats.from_dict(v) for k, v in d["per_category"].items()},
                   None if d.get("invalid_score") is None else float(d["invalid_score"]))


def _group_stats(scores: Sequence[float], invalid_score: float | None) -> GroupStats:
    arr = np.asarray(scores, dtype=np.float64)
    ok = np.isfinite(arr)
    n_valid = int(ok.sum())
    mean = float(np.mean(arr[ok])) if n_valid else math.nan
    pen = None
    if invalid_score is not None and arr.size:
        pen = float(np.mean(np.where(ok, arr, float(invalid_score))))
    return GroupStats(mean, int(arr.size), n_valid, int(arr.size) - n_valid, pen)


def _as_row(row: NaviTraceRow | Sequence[Any], i: int) -> NaviTraceRow:
    if not isinstance(row, NaviTraceRow):
        try:
            sample_id, embodiment, categories, result = row
        except (TypeError, ValueError):
            raise ValueError(f"row {i}: expected NaviTraceRow or (sample_id, embodiment, categories, TraceScore)") \
                from None
        row = NaviTraceRow(str(sample_id), str(embodiment), tuple(categories), result)
    if not isinstance(row.result, TraceScore):
        raise ValueError(f"row {i} (sample {row.sample_id!r}): result must be a TraceScore")
    if isinstance(row.categories, str):
        raise ValueError(f"row {i} (sample {row.sample_id!r}): categories must be a list of strings, not a string")
    if row.embodiment not in EMBODIMENTS:
        raise ValueError(f"row {i} (sample {row.sample_id!r}): unknown embodiment {row.embodiment!r}")
    return row


def aggregate(rows: Sequence[NaviTraceRow | Sequence[Any]], preset: str | NaviTracePreset = "navitrace",
              invalid_score: float | None = None) -> NaviTraceSummary:
    """Overall, per-embodiment and per-category means, as the reference's summary cell computes them.

    Invalid (NaN) rows are dropped from every mean and counted in ``n_invalid``. Per category, each row
    counts once per entry of its category list (pandas ``explode``); a row without categories appears only
    in the overall and per-embodiment stats.

    Args:
        rows: :class:`NaviTraceRow` or ``(sample_id, embodiment, categories, TraceScore)`` tuples.
        preset: The preset the rows were scored with (recorded; decides whether ``invalid_score`` is allowed).
        invalid_score: Strict presets only: also report ``penalized_mean`` with invalid rows at this score
            (defaults to the preset's ``invalid_score``).

    Returns:
        A :class:`NaviTraceSummary`.
    """
    cfg = get_preset(preset)
    if invalid_score is None:
        invalid_score = cfg.invalid_score
    elif cfg.reproduce_quirks:
        raise ValueError(f"preset {cfg.name!r} reproduces the reference, which drops invalid rows; "
                         "invalid_score is only supported by navitrace-strict")
    parsed = [_as_row(r, i) for i, r in enumerate(rows)]
    by_emb: dict[str, list[float]] = {}
    by_cat: dict[str, list[float]] = {}
    for r in parsed:
        by_emb.setdefault(r.embodiment, []).append(r.result.score)
        for cat in r.categories:
            by_cat.setdefault(str(cat), []).append(r.result.score)
    return NaviTraceSummary(
        cfg.name, cfg.reference_commit, _group_stats([r.result.score for r in parsed], invalid_score),
        {k: _group_stats(by_emb[k], invalid_score) for k in sorted(by_emb)},
        {k: _group_stats(by_cat[k], invalid_score) for k in sorted(by_cat)},
        None if invalid_score is None else float(invalid_score))
