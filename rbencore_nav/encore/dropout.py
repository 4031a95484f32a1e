"""Reasoning Dropout (paper Alg. 1) and the trace builders of the baselines.

For each demonstration, :func:`build_warmstart` draws ``M`` traces; in each trace every *available* primitive
is kept independently with probability ``1 - d``, and the trace goes to the prior set ``(Z, A | C)`` or the
posterior set ``(Z | C, A)`` with probability 1/2 each. Empty traces (everything dropped) are kept: the empty
strategy is part of the power set Alg. 1 samples from (a prior item then trains the action alone, a posterior
item an empty explanation).

Determinism: every demonstration gets its own generator seeded with ``[seed, h(demo.id)]`` where ``h`` is the
first 8 bytes of SHA-256 of the id, so the traces of a demonstration depend only on ``(seed, id, d, M, types)``,
not on the other demonstrations or their order. Per trace the draws are, in order: one uniform per primitive
type (canonical order, drawn even for unavailable primitives so availability of one primitive never shifts
another's draws), then one uniform for the prior/posterior side. With ``shuffle=True`` the order inside each
trace comes from a second per-demonstration stream (``[seed, h(id), 1]``), so ``shuffle`` changes only the
order inside traces, never which primitives are kept or which side a trace goes to.
Items are listed by ``(demo id, trace index)``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.core.records import Demonstration, PrimitiveType, ReasoningTrace
from rbencore_nav.encore.sequences import Sequence as RenderedSequence
from rbencore_nav.encore.sequences import render

TraceItem = tuple[str, ReasoningTrace]


def demo_rng(seed: int, demo_id: str, stream: int = 0) -> np.random.Generator:
    """The per-demonstration generator ``default_rng([seed, int(sha256(id)[:8])])`` (``stream`` 1 appended for
    the shuffle stream)."""
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    h = int.from_bytes(hashlib.sha256(demo_id.encode("utf-8")).digest()[:8], "big")
    return np.random.default_rng([int(seed), h] + ([stream] if stream else []))


@dataclass(frozen=True)
class WarmstartSet:
    """The warm-start dataset D_warm of Alg. 1.

    Attributes:
        prior: ``((demo id, trace), ...)`` items trained as ``(Z, A | C)``.
        posterior: ``((demo id, trace), ...)`` items trained as ``(Z | C, A)``.
        d: Dropout rate.
        M: Traces per demonstration.
        seed: The seed.
        shuffle: Whether primitive order was shuffled per trace (else canonical = ``types`` order).
        types: The primitive types (canonical order) used to build and render the traces.
        keep_rate: ``{primitive: kept / (available x M)}`` realised over all traces (NaN when never available).
        available: ``{primitive: number of demonstrations that have a text for it}``.
    """

    prior: tuple[TraceItem, ...]
    posterior: tuple[TraceItem, ...]
    d: float
    M: int
    seed: int
    shuffle: bool
    types: tuple[PrimitiveType, ...]
    keep_rate: Mapping[str, float]
    available: Mapping[str, int]

    def to_sequences(self, demos: Sequence[Demonstration], action_format: str = "metres") -> list[RenderedSequence]:
        """Render prior items as kind ``"prior"`` and posterior items as ``"posterior"`` (prior first), actions
        written in ``action_format``."""
        by_id = _index(demos)
        out = []
        for kind, items in (("prior", self.prior), ("posterior", self.posterior)):
            for demo_id, trace in items:
                if demo_id not in by_id:
                    raise KeyError(f"warm-start item refers to demonstration {demo_id!r}, which was not given")
                out.append(render(by_id[demo_id], trace, kind, self.types, action_format=action_format))
        return out

    def to_dict(self) -> dict[str, Any]:
        def items(xs: tuple[TraceItem, ...]) -> list[dict[str, Any]]:
            return [{"demo_id": i, **t.to_dict()} for i, t in xs]

        return {"d": self.d, "M": self.M, "seed": self.seed, "shuffle": self.shuffle,
                "types": [t.to_dict() for t in self.types], "keep_rate": dict(self.keep_rate),
                "available": dict(self.available), "prior": items(self.prior), "posterior": items(self.posterior)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> WarmstartSet:
        def items(xs: Sequence[Mapping[str, Any]]) -> tuple[TraceItem, ...]:
            return tuple((str(x["demo_id"]), ReasoningTrace.from_dict(x)) for x in xs)

        return cls(prior=items(d["prior"]), posterior=items(d["posterior"]), d=float(d["d"]), M=int(d["M"]),
                   seed=int(d["seed"]), shuffle=bool(d["shuffle"]),
                   types=tuple(PrimitiveType.from_dict(t) for t in d["types"]),
                   keep_rate={k: float(v) for k, v in d["keep_rate"].items()},
                   available={k: int(v) for k, v in d["available"].items()})


def _index(demos: Sequence[Demonstration]) -> dict[str, Demonstration]:
    by_id: dict[str, Demonstration] = {}
    for demo in demos:
        if demo.id in by_id:
            raise ValueError(f"duplicate demonstration id {demo.id!r}")
        by_id[demo.id] = demo
    return by_id


def _check_args(d: float, M: int, types: Sequence[PrimitiveType]) -> None:
    if not (0.0 <= float(d) <= 1.0):
        raise ValueError(f"dropout rate d must be in [0, 1], got {d}")
    if isinstance(M, bool) or int(M) != M or M < 1:
        raise ValueError(f"M (traces per demonstration) must be a positive integer, got {M!r}")
    names = [t.name for t in types]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"primitive_types must be non-empty with unique names, got {names}")


def _demo_traces(demo: Demonstration, types: Sequence[PrimitiveType], d: float, M: int, seed: int,
                 shuffle: bool) -> list[tuple[bool, tuple[str, ...]]]:
    """``M`` draws ``(to_prior, kept names in trace order)`` for one demonstration."""
    rng = demo_rng(seed, demo.id)
    order_rng = demo_rng(seed, demo.id, stream=1) if shuffle else None
    out = []
    for _ in range(M):
        u = rng.random(len(types))
        kept = [t.name for t, ui in zip(types, u, strict=True) if t.name in demo.primitives and ui < 1.0 - d]
        to_prior = bool(rng.random() < 0.5)
        if order_rng is not None and len(kept) > 1:
            kept = [kept[i] for i in order_rng.permutation(len(kept))]
        out.append((to_prior, tuple(kept)))
    return out


def build_warmstart(demos: Sequence[Demonstration], primitive_types: Sequence[PrimitiveType], d: float, M: int,
                    seed: int, *, shuffle: bool = False) -> WarmstartSet:
    """Build D_warm by Reasoning Dropout (Alg. 1, lines 2-8).

    Args:
        demos: Demonstrations with their primitive texts (ids must be unique).
        primitive_types: The hypothesised primitives R, canonical order. Demo primitives not listed are ignored.
        d: Dropout rate in [0, 1] (paper: 0.5 for driving, 0.2 for LIBERO).
        M: Traces per demonstration (>= 1).
        seed: Non-negative seed.
        shuffle: Shuffle the primitive order inside each trace (the paper's AV example is not in canonical
            order); the kept subsets are identical to ``shuffle=False``.

    Returns:
        The :class:`WarmstartSet`, items sorted by ``(demo id, trace index)``.
    """
    types = tuple(primitive_types)
    _check_args(d, M, types)
    by_id = _index(demos)
    available = {t.name: sum(1 for x in by_id.values() if t.name in x.primitives) for t in types}
    kept_count = dict.fromkeys(available, 0)
    prior: list[TraceItem] = []
    posterior: list[TraceItem] = []
    for demo_id in sorted(by_id):
        demo = by_id[demo_id]
        for to_prior, names in _demo_traces(demo, types, float(d), int(M), int(seed), shuffle):
            for name in names:
                kept_count[name] += 1
            (prior if to_prior else posterior).append((demo_id, ReasoningTrace.from_demo(demo, names)))
    keep_rate = {n: (kept_count[n] / (available[n] * M)) if available[n] else float("nan") for n in available}
    return WarmstartSet(tuple(prior), tuple(posterior), float(d), int(M), int(seed), bool(shuffle), types,
                        keep_rate, available)


def all_primitives_traces(demos: Sequence[Demonstration], types: Sequence[PrimitiveType]) -> list[TraceItem]:
    """The ``"all"`` baseline: per demonstration one trace with every available primitive, canonical order."""
    by_id = _index(demos)
    return [(i, ReasoningTrace.from_demo(by_id[i], [t.name for t in types if t.name in by_id[i].primitives]))
            for i in sorted(by_id)]


def all_primitives_sequences(demos: Sequence[Demonstration], types: Sequence[PrimitiveType],
                             kind: str = "prior", action_format: str = "metres") -> list[RenderedSequence]:
    """:func:`all_primitives_traces` rendered as ``kind`` sequences (``"prior"`` trains the all-reasoning policy)."""
    by_id = _index(demos)
    return [render(by_id[i], trace, kind, types, action_format=action_format)
            for i, trace in all_primitives_traces(demos, types)]


def no_reasoning(demos: Sequence[Demonstration], action_format: str = "metres") -> list[RenderedSequence]:
    """The no-reasoning baseline: one ``"noreason"`` sequence ``prompt(C) -> A`` per demonstration (id order)."""
    by_id = _index(demos)
    return [render(by_id[i], None, "noreason", (), action_format=action_format) for i in sorted(by_id)]
