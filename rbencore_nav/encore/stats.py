"""Primitive statistics of a refinement run: frequencies, information benefit (Prop. 1), refined log-odds.

For a primitive R and one demonstration with candidates Z_1..Z_K and log-weights log w_k, let
S_R = {k : R in Z_k} and S_notR its complement. Computed in log space (logsumexp - log count):

* ``delta_i`` (Proposition 1 estimate of Delta I_R, nats): the mean over demos of
  log(mean_{k in S_R} w_k / mean_{k in S_notR} w_k). It estimates Delta I_R only under the Proposition's
  assumption q(Z_R | C, A) = p(Z_R | C) (check ``freq_candidates`` against 1 - d);
* ``weighted_log_odds`` (the refined preference of App. C, Rao-Blackwellised): the mean over demos of
  log(sum_{k in S_R} w_k / sum_{k in S_notR} w_k), i.e. the log-odds that the SIR draw contains R. Under the
  assumption it approaches Delta I_R + log((1 - d) / d) as K grows;
* ``refined_log_odds``: log(f / (1 - f)) of the frequency f of R among the refined traces (the dataset view).

* ``action_term_diff`` / ``reasoning_term_diff`` (the weight decomposition): the mean over demos of
  mean_{k in S_R} t_k - mean_{k in S_notR} t_k for the action term t = log p(A | C, Z) and for the reasoning term
  t = log p(Z | C) - log q(Z | C, A); their sum is the mean log-weight difference. A primitive whose reasoning
  term is strongly negative is pruned because its TEXT is hard for the prior to predict (on small models mostly
  a length effect), not because it informs the action.

A demonstration where S_R or S_notR is empty is skipped and counted in ``n_one_side_empty``; one where a side
has only zero weights (its log-ratio is infinite) is skipped and counted in ``n_zero_weight_side``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.encore.refine import RefineRecord, logsumexp

log = logging.getLogger(__name__)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _log_odds(f: float) -> float:
    if f <= 0.0:
        return -math.inf
    if f >= 1.0:
        return math.inf
    return math.log(f) - math.log1p(-f)


@dataclass(frozen=True)
class PrimitiveStat:
    """Statistics of one primitive (module docstring for the definitions).

    Attributes:
        name: Primitive name.
        freq_candidates: Fraction of all raw posterior candidates containing it.
        freq_refined: Fraction of refined traces containing it.
        candidate_log_odds: log-odds of ``freq_candidates`` (the empirical warmstart preference).
        refined_log_odds: log-odds of ``freq_refined``.
        delta_i: Proposition 1 estimate of Delta I_R (nats); NaN when no demo was usable.
        weighted_log_odds: Mean per-demo log-odds of the SIR draw containing it; NaN when no demo was usable.
        action_term_diff: Mean with-minus-without difference of log p(A | C, Z) (nats); NaN when no demo usable.
        reasoning_term_diff: Mean with-minus-without difference of log p(Z | C) - log q(Z | C, A) (nats).
        n_used: Demonstrations entering ``delta_i``, ``weighted_log_odds`` and the term differences.
        n_one_side_empty: Demonstrations skipped because no candidate had (or lacked) the primitive.
        n_zero_weight_side: Demonstrations skipped because one side had only zero weights.
    """

    name: str
    freq_candidates: float
    freq_refined: float
    candidate_log_odds: float
    refined_log_odds: float
    delta_i: float
    weighted_log_odds: float
    n_used: int
    n_one_side_empty: int
    n_zero_weight_side: int
    action_term_diff: float = math.nan
    reasoning_term_diff: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; infinite or NaN values are written as ``None`` (see the counts)."""
        return {"name": self.name, "freq_candidates": self.freq_candidates, "freq_refined": self.freq_refined,
                "candidate_log_odds": _finite_or_none(self.candidate_log_odds),
                "refined_log_odds": _finite_or_none(self.refined_log_odds),
                "delta_i": _finite_or_none(self.delta_i),
                "weighted_log_odds": _finite_or_none(self.weighted_log_odds),
                "action_term_diff": _finite_or_none(self.action_term_diff),
                "reasoning_term_diff": _finite_or_none(self.reasoning_term_diff), "n_used": self.n_used,
                "n_one_side_empty": self.n_one_side_empty, "n_zero_weight_side": self.n_zero_weight_side}


@dataclass(frozen=True)
class PrimitiveStats:
    """Statistics of a refined set.

    Attributes:
        primitives: One :class:`PrimitiveStat` per primitive, in the requested order.
        n_demos: Number of refine records.
        n_candidates: Total number of candidates (sum of K).
        mean_ess: Mean effective sample size.
        mean_bound: Mean IWAE bound (nats).
        length_unit: ``"tokens"`` (``length_fn`` given), ``"chars"`` (``render_fn`` only) or None.
        mean_length_refined: Mean length of the refined traces (None without ``render_fn``).
        mean_length_candidates: Mean length of all candidates (None without ``render_fn``).
        n_well_formed: Candidates that are well formed (text parses and re-renders to itself, ended in time).
        n_hit_cap: Candidates that reached the generation cap.
        n_fallback: Demonstrations whose draw fell back to the exact weights (``malformed = reject``).
        n_drawn_malformed: Demonstrations whose drawn candidate is not well formed.
        n_drawn_empty: Demonstrations whose drawn candidate has no primitive.
        mean_action_term: Mean over all candidates of log p(A | C, Z) (nats).
        mean_reasoning_term: Mean over all candidates of log p(Z | C) - log q(Z | C, A) (nats).
        ess_quantiles: ESS at the 10 / 50 / 90 % quantiles over demonstrations.
        n_degenerate: Demonstrations with ESS < 1.5 (the draw is nearly an argmax).
    """

    primitives: tuple[PrimitiveStat, ...]
    n_demos: int
    n_candidates: int
    mean_ess: float
    mean_bound: float
    length_unit: str | None = None
    mean_length_refined: float | None = None
    mean_length_candidates: float | None = None
    n_well_formed: int = 0
    n_hit_cap: int = 0
    n_fallback: int = 0
    n_drawn_malformed: int = 0
    n_drawn_empty: int = 0
    mean_action_term: float = math.nan
    mean_reasoning_term: float = math.nan
    ess_quantiles: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    n_degenerate: int = 0

    @property
    def degenerate(self) -> bool:
        """Refinement selected nothing: every drawn trace is empty, or ESS < 1.5 for nearly every demo (>= 90 %)."""
        return self.n_drawn_empty == self.n_demos or self.n_degenerate >= 0.9 * self.n_demos

    def __getitem__(self, name: str) -> PrimitiveStat:
        for p in self.primitives:
            if p.name == name:
                return p
        raise KeyError(f"no statistics for primitive {name!r}; have {[p.name for p in self.primitives]}")

    def to_dict(self) -> dict[str, Any]:
        return {"n_demos": self.n_demos, "n_candidates": self.n_candidates, "mean_ess": self.mean_ess,
                "mean_bound": _finite_or_none(self.mean_bound), "length_unit": self.length_unit,
                "mean_length_refined": self.mean_length_refined,
                "mean_length_candidates": self.mean_length_candidates, "n_well_formed": self.n_well_formed,
                "n_hit_cap": self.n_hit_cap, "n_fallback": self.n_fallback,
                "n_drawn_malformed": self.n_drawn_malformed, "n_drawn_empty": self.n_drawn_empty,
                "mean_action_term": _finite_or_none(self.mean_action_term),
                "mean_reasoning_term": _finite_or_none(self.mean_reasoning_term),
                "ess_quantiles": [_finite_or_none(q) for q in self.ess_quantiles], "n_degenerate": self.n_degenerate,
                "degenerate": self.degenerate, "primitives": [p.to_dict() for p in self.primitives]}


def _membership(traces: Sequence[Any], names: Sequence[str], cache: dict[int, list[bool]]) -> np.ndarray:
    """``(len(traces), len(names))`` bool: trace k contains primitive r.

    ``cache`` maps ``id(trace)`` to its row; valid while the records (which hold the traces) are alive.
    """
    rows = []
    for t in traces:
        row = cache.get(id(t))
        if row is None:
            strategy = t.strategy
            row = cache[id(t)] = [n in strategy for n in names]
        rows.append(row)
    return np.array(rows, dtype=bool).reshape(len(traces), len(names))


def demo_log_ratios(log_w: np.ndarray, member: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-primitive log-ratios of one demonstration.

    Args:
        log_w: Log importance weights, shape ``(K,)``.
        member: ``(K, P)`` membership of each candidate.

    Returns:
        ``(delta (P,), log_odds (P,), status (P,))``: log(mean w in / mean w out), log(sum w in / sum w out),
        and status 0 = usable, 1 = a side is empty, 2 = a side has only zero weights.
    """
    n_in = member.sum(axis=0)
    n_out = member.shape[0] - n_in
    masked = np.where(member, log_w[:, None], -np.inf)
    masked_out = np.where(~member, log_w[:, None], -np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        lse_in = logsumexp(masked, axis=0)
        lse_out = logsumexp(masked_out, axis=0)
        delta = (lse_in - np.log(n_in)) - (lse_out - np.log(n_out))
    empty = (n_in == 0) | (n_out == 0)
    zero = ~empty & (np.isneginf(lse_in) | np.isneginf(lse_out))
    status = np.where(empty, 1, np.where(zero, 2, 0))
    return delta, lse_in - lse_out, status


def term_differences(terms: np.ndarray, member: np.ndarray) -> np.ndarray:
    """Per primitive, mean of ``terms`` over candidates with it minus over candidates without it.

    Args:
        terms: ``(K,)`` per-candidate values (e.g. the action term), finite.
        member: ``(K, P)`` membership.

    Returns:
        ``(P,)``; NaN where a side is empty.
    """
    n_in = member.sum(axis=0)
    n_out = member.shape[0] - n_in
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_in = (terms[:, None] * member).sum(axis=0) / n_in
        mean_out = (terms[:, None] * ~member).sum(axis=0) / n_out
    return np.where((n_in > 0) & (n_out > 0), mean_in - mean_out, np.nan)


def _lengths(records: Sequence[RefineRecord], length_fn: Callable[[str], int] | None,
             render_fn: Callable[[Any], str] | None) -> tuple[str | None, float | None, float | None]:
    if render_fn is None:
        if length_fn is not None:
            raise ValueError("length_fn needs render_fn (a trace -> text function) to measure trace lengths")
        return None, None, None
    measure = length_fn if length_fn is not None else len
    cache: dict[Any, int] = {}

    def length(t: Any) -> int:
        try:
            if t not in cache:
                cache[t] = int(measure(render_fn(t)))
            return cache[t]
        except TypeError:  # unhashable trace type
            return int(measure(render_fn(t)))

    refined = float(np.mean([length(r.trace) for r in records]))
    cands = float(np.mean([length(c.trace) for r in records for c in r.candidates]))
    return ("tokens" if length_fn is not None else "chars"), refined, cands


def primitive_stats(records: Iterable[RefineRecord], primitive_names: Sequence[str] | None = None, *,
                    length_fn: Callable[[str], int] | None = None,
                    render_fn: Callable[[Any], str] | None = None) -> PrimitiveStats:
    """Statistics of a refined set (module docstring).

    Args:
        records: Refine records (e.g. from :func:`~rbencore_nav.encore.refine.refine`).
        primitive_names: Primitives to report, in order; default: every name seen in a candidate, sorted.
        length_fn: Text -> length in tokens (e.g. ``lambda s: len(tokenizer(s).input_ids)``); needs ``render_fn``.
        render_fn: Trace -> text; trace lengths are characters of this text unless ``length_fn`` is given.

    Returns:
        A :class:`PrimitiveStats`.
    """
    recs = list(records)
    if not recs:
        raise ValueError("primitive_stats needs at least one refine record")
    names = list(primitive_names) if primitive_names is not None else sorted(
        {n for r in recs for c in r.candidates for n in c.strategy})
    n_p = len(names)
    cand_hits, refined_hits = np.zeros(n_p), np.zeros(n_p)
    sums = np.zeros((4, n_p))
    counts = np.zeros((3, n_p), dtype=np.int64)
    cache: dict[int, list[bool]] = {}
    for r in recs:
        member = _membership([c.trace for c in r.candidates], names, cache)
        cand_hits += member.sum(axis=0)
        refined_hits += member[r.index]
        delta, odds, status = demo_log_ratios(np.asarray(r.log_w), member)
        action_diff = term_differences(np.asarray(r.log_action), member)
        reason_term = np.asarray(r.reasoning_term)
        reason_diff = term_differences(np.where(np.isfinite(reason_term), reason_term, 0.0), member)
        ok = status == 0
        sums[0, ok] += delta[ok]
        sums[1, ok] += odds[ok]
        sums[2, ok] += np.nan_to_num(action_diff[ok])
        sums[3, ok] += np.nan_to_num(reason_diff[ok])
        counts[:, :] += np.stack([status == s for s in range(3)])
    n_cand = int(sum(r.k for r in recs))
    prims = []
    for j, name in enumerate(names):
        used = int(counts[0, j])
        fc, fr = float(cand_hits[j] / n_cand), float(refined_hits[j] / len(recs))
        prims.append(PrimitiveStat(
            name=name, freq_candidates=fc, freq_refined=fr, candidate_log_odds=_log_odds(fc),
            refined_log_odds=_log_odds(fr), delta_i=float(sums[0, j] / used) if used else math.nan,
            weighted_log_odds=float(sums[1, j] / used) if used else math.nan, n_used=used,
            n_one_side_empty=int(counts[1, j]), n_zero_weight_side=int(counts[2, j]),
            action_term_diff=float(sums[2, j] / used) if used else math.nan,
            reasoning_term_diff=float(sums[3, j] / used) if used else math.nan))
        if used < len(recs):
            log.debug("primitive %r: %d of %d demos skipped (%d one side empty, %d zero-weight side)", name,
                     len(recs) - used, len(recs), counts[1, j], counts[2, j])
    unit, len_ref, len_cand = _lengths(recs, length_fn, render_fn)
    ess = np.array([r.ess for r in recs])
    action = np.concatenate([np.asarray(r.log_action) for r in recs])
    reason = np.concatenate([np.asarray(r.reasoning_term) for r in recs])
    return PrimitiveStats(
        primitives=tuple(prims), n_demos=len(recs), n_candidates=n_cand, mean_ess=float(ess.mean()),
        mean_bound=float(np.mean([r.bound for r in recs])), length_unit=unit, mean_length_refined=len_ref,
        mean_length_candidates=len_cand, n_well_formed=sum(c.well_formed for r in recs for c in r.candidates),
        n_hit_cap=sum(c.hit_cap for r in recs for c in r.candidates), n_fallback=sum(r.fallback for r in recs),
        n_drawn_malformed=sum(not r.drawn.well_formed for r in recs),
        n_drawn_empty=sum(not r.drawn.strategy for r in recs),
        mean_action_term=float(np.mean(action[np.isfinite(action)])) if np.isfinite(action).any() else math.nan,
        mean_reasoning_term=float(np.mean(reason[np.isfinite(reason)])) if np.isfinite(reason).any() else math.nan,
        ess_quantiles=tuple(float(q) for q in np.quantile(ess, [0.1, 0.5, 0.9])), n_degenerate=int((ess < 1.5).sum()))
