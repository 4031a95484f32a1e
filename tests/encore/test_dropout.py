"""Reasoning Dropout (Alg. 1): rates, split, determinism, order independence, shuffle, baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rbencore_nav.core.records import DRIVING_PRIMITIVES, Context, Demonstration
from rbencore_nav.encore.dropout import (
    WarmstartSet,
    all_primitives_sequences,
    all_primitives_traces,
    build_warmstart,
    demo_rng,
    no_reasoning,
)

NAMES = [t.name for t in DRIVING_PRIMITIVES]


def _demos(n: int, missing_every: int = 0) -> list[Demonstration]:
    out = []
    for i in range(n):
        prims = {name: f"{name} text {i}" for name in NAMES}
        if missing_every and i % missing_every == 0:
            prims.pop("Experience")
        out.append(Demonstration(id=f"tok{i:03d}", domain="driving", context=Context(text=f"ego {i}"),
                                 action=np.full((6, 2), float(i)), primitives=prims))
    return out


def _all_items(ws: WarmstartSet):
    return list(ws.prior) + list(ws.posterior)


@pytest.mark.parametrize("d", [0.2, 0.5])
def test_keep_rate_and_split_within_binomial_bounds(d):
    demos = _demos(120, missing_every=4)
    ws = build_warmstart(demos, DRIVING_PRIMITIVES, d=d, M=8, seed=3)
    assert ws.available["Experience"] == 90 and ws.available["Perception"] == 120
    for name in NAMES:
        trials = ws.available[name] * 8
        kept = sum(name in t.strategy for _, t in _all_items(ws))
        assert kept / trials == pytest.approx(ws.keep_rate[name])
        assert abs(kept - trials * (1 - d)) <= 4 * math.sqrt(trials * d * (1 - d))
    n = len(_all_items(ws))
    assert n == 120 * 8
    assert abs(len(ws.prior) - n / 2) <= 4 * math.sqrt(n / 4)


def test_unavailable_primitives_never_appear():
    ws = build_warmstart(_demos(20, missing_every=2), DRIVING_PRIMITIVES, d=0.0, M=3, seed=0)
    for demo_id, trace in _all_items(ws):
        i = int(demo_id[3:])
        assert ("Experience" in trace.strategy) == (i % 2 != 0)
        assert len(trace.steps) == (5 if i % 2 == 0 else 6)  # d = 0 keeps everything available


def test_d_one_gives_empty_traces():
    ws = build_warmstart(_demos(5), DRIVING_PRIMITIVES, d=1.0, M=2, seed=0)
    assert all(t.steps == () for _, t in _all_items(ws))
    assert all(v == 0.0 for v in ws.keep_rate.values())


def test_deterministic_and_order_independent():
    demos = _demos(30)
    a = build_warmstart(demos, DRIVING_PRIMITIVES, d=0.5, M=4, seed=7)
    b = build_warmstart(demos[::-1], DRIVING_PRIMITIVES, d=0.5, M=4, seed=7)
    c = build_warmstart(demos[:10], DRIVING_PRIMITIVES, d=0.5, M=4, seed=7)
    assert a.to_dict() == b.to_dict()
    sub = {i for i in (d.id for d in demos[:10])}
    assert [x for x in a.prior if x[0] in sub] == list(c.prior)
    other = build_warmstart(demos, DRIVING_PRIMITIVES, d=0.5, M=4, seed=8)
    assert other.to_dict()["prior"] != a.to_dict()["prior"]


def test_canonical_order_by_default_and_shuffle_keeps_strategies():
    demos = _demos(40)
    plain = build_warmstart(demos, DRIVING_PRIMITIVES, d=0.3, M=3, seed=1)
    shuf = build_warmstart(demos, DRIVING_PRIMITIVES, d=0.3, M=3, seed=1, shuffle=True)
    for _, t in _all_items(plain):
        assert list(t.names) == [n for n in NAMES if n in t.strategy]
    assert [(i, t.strategy) for i, t in _all_items(plain)] == [(i, t.strategy) for i, t in _all_items(shuf)]
    assert any(list(t.names) != [n for n in NAMES if n in t.strategy] for _, t in _all_items(shuf))


def test_sequences_kinds_and_dict_round_trip():
    demos = _demos(6)
    ws = build_warmstart(demos, DRIVING_PRIMITIVES, d=0.5, M=2, seed=0)
    seqs = ws.to_sequences(demos)
    assert [s.kind for s in seqs] == ["prior"] * len(ws.prior) + ["posterior"] * len(ws.posterior)
    for s, (demo_id, trace) in zip(seqs, list(ws.prior) + list(ws.posterior), strict=True):
        assert s.demo_id == demo_id and s.reasoning == trace.render(DRIVING_PRIMITIVES)
        if s.kind == "posterior":
            assert "Planned Trajectory:" in s.prompt and "Planned Trajectory:" not in s.completion
        else:
            assert s.completion.endswith(s.action)
    back = WarmstartSet.from_dict(ws.to_dict())
    assert back.to_dict() == ws.to_dict()
    with pytest.raises(KeyError, match="tok000"):
        ws.to_sequences(demos[1:])


def test_demo_rng_is_the_documented_stream():
    import hashlib

    h = int.from_bytes(hashlib.sha256(b"tok001").digest()[:8], "big")
    assert demo_rng(5, "tok001").random() == np.random.default_rng([5, h]).random()


@pytest.mark.parametrize("kwargs, match", [
    ({"d": 1.5, "M": 1}, "dropout rate"), ({"d": 0.5, "M": 0}, "positive integer"),
    ({"d": 0.5, "M": 2.5}, "positive integer"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_warmstart(_demos(2), DRIVING_PRIMITIVES, seed=0, **kwargs)


def test_duplicate_ids_rejected():
    d = _demos(2)
    with pytest.raises(ValueError, match="duplicate demonstration id 'tok000'"):
        build_warmstart([d[0], d[0]], DRIVING_PRIMITIVES, d=0.5, M=1, seed=0)


def test_baselines():
    demos = _demos(4, missing_every=2)
    items = all_primitives_traces(demos[::-1], DRIVING_PRIMITIVES)
    assert [i for i, _ in items] == ["tok000", "tok001", "tok002", "tok003"]
    assert list(items[0][1].names) == [n for n in NAMES if n != "Experience"]
    assert list(items[1][1].names) == NAMES
    seqs = all_primitives_sequences(demos, DRIVING_PRIMITIVES)
    assert all(s.kind == "prior" and s.reasoning for s in seqs)
    nr = no_reasoning(demos)
    assert [s.kind for s in nr] == ["noreason"] * 4
    assert all(s.reasoning == "" and s.completion == s.action for s in nr)
