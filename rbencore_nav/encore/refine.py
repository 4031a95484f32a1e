"""Model-agnostic refinement by sampling-importance-resampling (paper Alg. 2, App. C).

For each demonstration (C, A) the model proposes K candidates Z_k ~ q(. | C, A) and scores exactly what it
sampled (:class:`Proposal`):

* ``log_posterior`` = log q(Z_k | C, A) of the sampled tokens at the sampling temperature T (the proposal the
  candidates really came from), in nats;
* ``log_joint`` = log p(Z_k, A | C) under the prior, and its action part ``log_action`` = log p(A | C, Z_k);
  the rest, ``log_joint - log_action`` = log p(Z_k | C), is the prior's probability of the reasoning itself.

Weights (``weighting``):

* ``joint`` (the paper): log w_k = log p(Z_k, A | C) - log q(Z_k | C, A) = **action term** log p(A | C, Z_k)
  + **reasoning term** [log p(Z_k | C) - log q(Z_k | C, A)]; exact importance weights of the proposal, so SIR
  targets p(Z | C, A);
* ``action`` (ablation): log w_k = log p(A | C, Z_k) -- how well each candidate predicts the action, without the
  reasoning term (which on small models acts like a length penalty).

Self-normalised weights w_k / sum w via logsumexp; IWAE bound L_K = logsumexp(log w^joint) - log K; effective
sample size ESS = 1 / sum(wbar_k^2) of the weights used for the draw; one index drawn from Cat(wbar) by inverse
CDF with one uniform.

Malformed candidates (``malformed``): a candidate is well formed when its text parses and re-renders to the same
text and ended within the token cap. ``keep`` (exact SIR, the default) weighs every candidate as sampled, so a
malformed one can be drawn and is then trained as sampled text; ``reject`` gives malformed candidates weight 0;
when a demonstration has no well-formed candidate at all, the exact weights are used and the record is flagged
``fallback`` (counted in every summary).

Seeds: the per-demonstration seeds passed to ``propose`` and the resampling RNG seed derive from
``(seed, demo.id)`` only, with SHA-256 (:func:`derive_seed`). A model whose proposals depend only on those
seeds (e.g. :class:`~rbencore_nav.encore.tabular.TabularModel`) gives the same records whatever the batch size,
demo order or number of processes; a batched neural sampler may depend on the batch composition too (see its
documentation; the runner fixes the composition).
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

SAMPLE_STREAM = "sample"
RESAMPLE_STREAM = "resample"
WEIGHTINGS = ("joint", "action")
MALFORMED_POLICIES = ("keep", "reject")


def derive_seed(seed: int, demo_id: str, stream: str) -> int:
    """A 63-bit seed that depends only on ``(seed, demo_id, stream)`` (SHA-256; stable across processes)."""
    blob = f"{int(seed)}\x1f{stream}\x1f{demo_id}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "big") >> 1


def logsumexp(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """log(sum(exp(x))) along ``axis`` without overflow; all ``-inf`` gives ``-inf``; no ``+inf``/NaN expected.

    A lean equivalent of ``scipy.special.logsumexp`` (parity-tested) for the per-demo hot path.
    """
    x = np.asarray(x, dtype=np.float64)
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return float(out.reshape(())) if axis is None else np.squeeze(out, axis=axis)


def _frozen(a: Any) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Candidate:
    """One posterior sample Z_k.

    Attributes:
        trace: The parsed trace (lenient parse of ``text``); its ``strategy`` is what the statistics count.
        text: The sampled text (None for models without text, e.g. the tabular model).
        well_formed: ``text`` parses and re-renders to exactly ``text`` and the sample ended before the cap.
        hit_cap: The sample reached the generation cap without an end token (its text is truncated).
        n_tokens: Sampled tokens (including the end token when produced).
    """

    trace: Any
    text: str | None = None
    well_formed: bool = True
    hit_cap: bool = False
    n_tokens: int = 0

    @property
    def strategy(self) -> frozenset[str]:
        """The primitive names of the parsed trace."""
        return self.trace.strategy

    def to_dict(self, trace_to_dict: Callable[[Any], Any] | None = None) -> dict[str, Any]:
        ser = trace_to_dict if trace_to_dict is not None else (lambda t: t.to_dict())
        return {"trace": ser(self.trace), "text": self.text, "well_formed": self.well_formed,
                "hit_cap": self.hit_cap, "n_tokens": self.n_tokens}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], trace_from_dict: Callable[[Any], Any]) -> Candidate:
        for f in ("trace", "well_formed", "hit_cap", "n_tokens"):
            if f not in d:
                raise ValueError(f"candidate: missing field {f!r}")
        text = d.get("text")
        return cls(trace_from_dict(d["trace"]), None if text is None else str(text), bool(d["well_formed"]),
                   bool(d["hit_cap"]), int(d["n_tokens"]))


@dataclass(frozen=True, eq=False)
class Proposal:
    """K candidates of one demonstration with their exact scores (module docstring), each shape ``(K,)``, nats."""

    candidates: tuple[Candidate, ...]
    log_joint: np.ndarray
    log_posterior: np.ndarray
    log_action: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "candidates", tuple(self.candidates))
        for f in ("log_joint", "log_posterior", "log_action"):
            a = _frozen(getattr(self, f))
            if a.shape != (len(self.candidates),):
                raise ValueError(f"proposal: {f} has shape {a.shape}, expected ({len(self.candidates)},)")
            object.__setattr__(self, f, a)


@dataclass(frozen=True, eq=False)
class RefineRecord:
    """The refinement result for one demonstration.

    Attributes:
        demo_id: The demonstration id.
        candidates: The K candidates, in sampling order.
        log_joint: log p(Z_k, A | C), ``(K,)``, nats; ``-inf`` allowed (weight 0).
        log_posterior: log q(Z_k | C, A) at the sampling temperature, ``(K,)``, nats; finite.
        log_action: log p(A | C, Z_k), ``(K,)``, nats (the action term).
        log_w: The log-weights used for the draw (``weighting``, ``malformed``), ``(K,)``.
        weights: Their self-normalised values, ``(K,)``, sum 1.
        index: The index drawn from Cat(weights).
        bound: The IWAE bound estimate ``logsumexp(log_joint - log_posterior) - log K`` (nats).
        ess: Effective sample size ``1 / sum(weights**2)`` of the draw's weights, in [1, K].
        weighting: ``joint`` or ``action``.
        malformed: ``keep`` or ``reject``.
        fallback: True when ``reject`` found no well-formed candidate and the exact weights were used.
    """

    demo_id: str
    candidates: tuple[Candidate, ...]
    log_joint: np.ndarray
    log_posterior: np.ndarray
    log_action: np.ndarray
    log_w: np.ndarray
    weights: np.ndarray
    index: int
    bound: float
    ess: float
    weighting: str = "joint"
    malformed: str = "keep"
    fallback: bool = False

    @property
    def k(self) -> int:
        return len(self.candidates)

    @property
    def drawn(self) -> Candidate:
        """The drawn candidate Z*."""
        return self.candidates[self.index]

    @property
    def trace(self) -> Any:
        """The drawn candidate's parsed trace."""
        return self.candidates[self.index].trace

    @property
    def reasoning_term(self) -> np.ndarray:
        """log p(Z_k | C) - log q(Z_k | C, A), ``(K,)``: the joint log-weight minus the action term."""
        return self.log_joint - self.log_action - self.log_posterior

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RefineRecord):
            return NotImplemented
        arrays = ("log_joint", "log_posterior", "log_action", "log_w", "weights")
        scalars = ("demo_id", "index", "bound", "ess", "weighting", "malformed", "fallback", "candidates")
        return (all(getattr(self, s) == getattr(other, s) for s in scalars)
                and all(np.array_equal(getattr(self, a), getattr(other, a)) for a in arrays))

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self, trace_to_dict: Callable[[Any], Any] | None = None) -> dict[str, Any]:
        """JSON-ready dict; ``-inf`` log-values are written as ``None`` (strict JSON has no infinities)."""
        return {"demo_id": self.demo_id, "k": self.k, "index": self.index, "bound": self.bound, "ess": self.ess,
                "weighting": self.weighting, "malformed": self.malformed, "fallback": self.fallback,
                "log_joint": _encode(self.log_joint), "log_posterior": _encode(self.log_posterior),
                "log_action": _encode(self.log_action), "log_w": _encode(self.log_w),
                "weights": self.weights.tolist(), "candidates": [c.to_dict(trace_to_dict) for c in self.candidates]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], trace_from_dict: Callable[[Any], Any]) -> RefineRecord:
        """Inverse of :meth:`to_dict`; raises naming the demo id and field on malformed input."""
        rid = d.get("demo_id", "?")
        fields = ("demo_id", "index", "bound", "ess", "weighting", "malformed", "fallback", "log_joint",
                  "log_posterior", "log_action", "log_w", "weights", "candidates")
        missing = [f for f in fields if f not in d]
        if missing:
            raise ValueError(f"refine record {rid!r}: missing fields {missing}")
        try:
            cands = tuple(Candidate.from_dict(c, trace_from_dict) for c in d["candidates"])
        except ValueError as exc:
            raise ValueError(f"refine record {rid!r}: {exc}") from None
        arrays = {f: _decode(d[f]) for f in ("log_joint", "log_posterior", "log_action", "log_w")}
        arrays["weights"] = _frozen(d["weights"])
        for f, a in arrays.items():
            if a.shape != (len(cands),):
                raise ValueError(f"refine record {rid!r}: field {f!r} has shape {a.shape}, expected ({len(cands)},)")
        index = int(d["index"])
        if not 0 <= index < len(cands):
            raise ValueError(f"refine record {rid!r}: index {index} out of range for {len(cands)} candidates")
        return cls(demo_id=str(d["demo_id"]), candidates=cands, index=index, bound=float(d["bound"]),
                   ess=float(d["ess"]), weighting=str(d["weighting"]), malformed=str(d["malformed"]),
                   fallback=bool(d["fallback"]), **arrays)


def _encode(a: np.ndarray) -> list[float | None]:
    return [None if x == -math.inf else float(x) for x in a.tolist()]


def _decode(values: Sequence[float | None]) -> np.ndarray:
    return _frozen([-math.inf if v is None else float(v) for v in values])


def normalise_log_weights(log_w: np.ndarray, demo_id: str = "?") -> tuple[np.ndarray, float, float]:
    """Self-normalised weights, ``logsumexp(log_w) - log K`` and ESS of one demonstration's log-weights.

    Raises:
        ValueError: Every weight is zero (all ``-inf``).
    """
    log_w = np.asarray(log_w, dtype=np.float64)
    if (log_w == -np.inf).all():
        raise ValueError(f"demo {demo_id!r}: every candidate has log-weight -inf (all weights zero)")
    total = float(logsumexp(log_w))
    weights = np.exp(log_w - total)
    weights = weights / weights.sum()
    return _frozen(weights), total - math.log(len(log_w)), float(1.0 / np.sum(weights ** 2))


def importance_weights(log_joint: np.ndarray, log_posterior: np.ndarray, demo_id: str = "?"
                       ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Validated log-weights, normalised weights, IWAE bound and ESS for one demonstration.

    Args:
        log_joint: log p(Z_k, A | C), shape ``(K,)``; ``-inf`` allowed, NaN/``+inf`` rejected.
        log_posterior: log q(Z_k | C, A), shape ``(K,)``; must be finite.
        demo_id: Used in error messages.

    Returns:
        ``(log_w (K,), weights (K,), bound, ess)``.
    """
    lp = np.asarray(log_joint, dtype=np.float64)
    lq = np.asarray(log_posterior, dtype=np.float64)
    k = lq.shape[0] if lq.ndim == 1 else -1
    if lp.ndim != 1 or lq.ndim != 1 or lp.shape != lq.shape or k < 1:
        raise ValueError(f"demo {demo_id!r}: log_joint {lp.shape} and log_posterior {lq.shape} must both "
                         "have shape (K,) with K >= 1")
    if np.isnan(lp).any() or (lp == np.inf).any():
        raise ValueError(f"demo {demo_id!r}: log_joint has NaN or +inf at candidates "
                         f"{np.flatnonzero(np.isnan(lp) | (lp == np.inf)).tolist()}")
    if not np.isfinite(lq).all():
        raise ValueError(f"demo {demo_id!r}: log_posterior is not finite at candidates "
                         f"{np.flatnonzero(~np.isfinite(lq)).tolist()}")
    log_w = lp - lq
    weights, bound, ess = normalise_log_weights(log_w, demo_id)
    return _frozen(log_w), weights, bound, ess


def selection_log_weights(proposal: Proposal, weighting: str = "joint", malformed: str = "keep",
                          demo_id: str = "?") -> tuple[np.ndarray, bool]:
    """The log-weights the draw uses, and whether ``reject`` had to fall back to the exact weights.

    Args:
        proposal: The demonstration's candidates and scores.
        weighting: ``joint`` (exact importance weights) or ``action`` (log p(A | C, Z) only).
        malformed: ``keep`` or ``reject`` (zero weight for candidates that are not well formed).
        demo_id: Used in error messages.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    if malformed not in MALFORMED_POLICIES:
        raise ValueError(f"malformed must be one of {MALFORMED_POLICIES}, got {malformed!r}")
    log_w, _, _, _ = importance_weights(proposal.log_joint, proposal.log_posterior, demo_id)
    if weighting == "action":
        if np.isnan(proposal.log_action).any() or (proposal.log_action == np.inf).any():
            raise ValueError(f"demo {demo_id!r}: log_action has NaN or +inf")
        log_w = proposal.log_action
    ok = np.array([c.well_formed for c in proposal.candidates], dtype=bool)
    if malformed == "reject" and not ok.all():
        if ok.any() and np.isfinite(np.where(ok, log_w, -np.inf)).any():
            return _frozen(np.where(ok, log_w, -np.inf)), False
        return _frozen(log_w), True
    return _frozen(log_w), False


def resample_index(weights: np.ndarray, rng: np.random.Generator) -> int:
    """Draw one index from Cat(weights) by inverse CDF; zero-weight entries are never drawn."""
    cdf = np.cumsum(weights)
    u = rng.random() * cdf[-1]
    last = int(np.flatnonzero(weights > 0)[-1])  # guards u * cdf[-1] rounding up to cdf[-1]
    return min(int(np.searchsorted(cdf, u, side="right")), last)


def refine_one(demo_id: str, proposal: Proposal, k: int, seed: int, *, weighting: str = "joint",
               malformed: str = "keep") -> RefineRecord:
    """Build the :class:`RefineRecord` of one demonstration from the model's proposal."""
    if len(proposal.candidates) != k:
        raise ValueError(f"demo {demo_id!r}: model returned {len(proposal.candidates)} candidates, expected K={k}")
    _, _, bound, _ = importance_weights(proposal.log_joint, proposal.log_posterior, demo_id)
    log_w, fallback = selection_log_weights(proposal, weighting, malformed, demo_id)
    weights, _, ess = normalise_log_weights(log_w, demo_id)
    rng = np.random.default_rng(derive_seed(seed, demo_id, RESAMPLE_STREAM))
    index = resample_index(weights, rng)
    return RefineRecord(demo_id=demo_id, candidates=proposal.candidates, log_joint=proposal.log_joint,
                        log_posterior=proposal.log_posterior, log_action=proposal.log_action, log_w=log_w,
                        weights=weights, index=index, bound=bound, ess=ess, weighting=weighting,
                        malformed=malformed, fallback=fallback)


def _chunks(demos: Iterable[Any], size: int) -> Iterator[list[Any]]:
    chunk: list[Any] = []
    for d in demos:
        chunk.append(d)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def refine(demos: Iterable[Any], model: Any, k: int, *, seed: int, temperature: float = 1.0,
           batch_size: int = 16, weighting: str = "joint", malformed: str = "keep") -> Iterator[RefineRecord]:
    """Refine each demonstration by SIR over K posterior candidates (paper Alg. 2), lazily.

    Args:
        demos: Objects with a unique ``.id`` (str); consumed lazily, ``batch_size`` at a time.
        model: A :class:`~rbencore_nav.encore.protocol.ReasoningModel` (``propose``).
        k: Number of candidates K >= 1.
        seed: Run seed; per-demo seeds derive from ``(seed, demo.id)``.
        temperature: Sampling temperature passed to the model (> 0); the model scores q at this temperature.
        batch_size: Demonstrations per ``propose`` call.
        weighting: ``joint`` or ``action`` (module docstring).
        malformed: ``keep`` or ``reject`` (module docstring).

    Yields:
        One :class:`RefineRecord` per demonstration, in input order.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"K must be an integer >= 1, got {k!r}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
    if weighting not in WEIGHTINGS or malformed not in MALFORMED_POLICIES:
        raise ValueError(f"weighting must be one of {WEIGHTINGS} and malformed one of {MALFORMED_POLICIES}, "
                         f"got {weighting!r}, {malformed!r}")
    k = int(k)
    seen: set[str] = set()
    for chunk in _chunks(demos, batch_size):
        for d in chunk:
            if d.id in seen:
                raise ValueError(f"duplicate demonstration id {d.id!r}")
            seen.add(d.id)
        seeds = [derive_seed(seed, d.id, SAMPLE_STREAM) for d in chunk]
        proposals = model.propose(chunk, k, temperature=temperature, seeds=seeds)
        if len(proposals) != len(chunk):
            raise ValueError(f"propose returned {len(proposals)} proposals for {len(chunk)} demos")
        for d, prop in zip(chunk, proposals, strict=True):
            yield refine_one(d.id, prop, k, seed, weighting=weighting, malformed=malformed)
