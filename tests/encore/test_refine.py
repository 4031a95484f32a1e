"""Tests for SIR refinement (paper Alg. 2): weights, bound, ESS, resampling, validation, determinism."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.special

from rbencore_nav.core.records import ReasoningTrace
from rbencore_nav.encore.protocol import ReasoningModel
from rbencore_nav.encore.refine import (
    Candidate,
    Proposal,
    RefineRecord,
    derive_seed,
    importance_weights,
    logsumexp,
    refine,
    refine_one,
    resample_index,
    selection_log_weights,
)
from rbencore_nav.encore.tabular import TabularModel


@dataclass(frozen=True)
class _Demo:
    id: str


class _Fixed:
    """A model proposing fixed candidates and log-probabilities, whatever the seed (action term: ``log_action``,
    default 0; ``well`` marks which candidates are well formed)."""

    def __init__(self, traces, log_joint, log_posterior, log_action=None, well=None):
        self.traces, self.lp, self.lq = list(traces), np.asarray(log_joint, float), np.asarray(log_posterior, float)
        self.la = np.zeros(len(self.lp)) if log_action is None else np.asarray(log_action, float)
        self.well = [True] * len(self.traces) if well is None else list(well)

    def propose(self, demos, k, *, temperature, seeds):
        cands = tuple(Candidate(t, str(t.names), w) for t, w in zip(self.traces[:k], self.well[:k], strict=True))
        return [Proposal(cands, self.lp[: len(cands)], self.lq[: len(cands)], self.la[: len(cands)]) for _ in demos]


def _traces(n):
    return [ReasoningTrace(((f"p{i}", f"text {i}"),)) for i in range(n)]


def _proposal(n, lp, lq, la=None):
    return Proposal(tuple(Candidate(t) for t in _traces(n)), lp, lq, np.zeros(len(lp)) if la is None else la)


def test_tabular_model_satisfies_protocol():
    assert isinstance(TabularModel(), ReasoningModel)
    assert isinstance(_Fixed([], [], []), ReasoningModel)


def test_weights_split_into_action_and_reasoning_terms():
    # log p = [-3, -4], log p(A|C,Z) = [-1, -3] -> log p(Z|C) = [-2, -1]; log q = [-2.5, -0.5]
    # joint log w = [-0.5, -3.5]; action term [-1, -3]; reasoning term [0.5, -0.5]
    model = _Fixed(_traces(2), [-3.0, -4.0], [-2.5, -0.5], log_action=[-1.0, -3.0])
    (joint,) = list(refine([_Demo("d")], model, 2, seed=0))
    np.testing.assert_allclose(joint.log_w, [-0.5, -3.5])
    np.testing.assert_allclose(joint.reasoning_term, [0.5, -0.5])
    np.testing.assert_allclose(joint.log_action, [-1.0, -3.0])
    assert joint.bound == pytest.approx(math.log((math.exp(-0.5) + math.exp(-3.5)) / 2), abs=1e-12)
    (action,) = list(refine([_Demo("d")], model, 2, seed=0, weighting="action"))
    np.testing.assert_allclose(action.log_w, [-1.0, -3.0])
    np.testing.assert_allclose(action.weights, [1 / (1 + math.exp(-2.0)), 1 / (1 + math.exp(2.0))])
    assert action.bound == joint.bound  # the IWAE bound always uses the exact joint weights
    assert action.weighting == "action" and joint.weighting == "joint"


def test_malformed_candidates_keep_reject_and_fallback():
    model = _Fixed(_traces(3), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], well=[True, False, True])
    keep = list(refine([_Demo(f"d{i}") for i in range(200)], model, 3, seed=1))
    assert {r.index for r in keep} == {0, 1, 2} and not any(r.fallback for r in keep)
    reject = list(refine([_Demo(f"d{i}") for i in range(200)], model, 3, seed=1, malformed="reject"))
    assert all(r.index != 1 and r.weights[1] == 0.0 and not r.fallback for r in reject)
    np.testing.assert_allclose(reject[0].weights, [0.5, 0.0, 0.5])
    none_ok = _Fixed(_traces(2), [0.0, -1.0], [0.0, 0.0], well=[False, False])
    (rec,) = list(refine([_Demo("x")], none_ok, 2, seed=0, malformed="reject"))
    assert rec.fallback and rec.malformed == "reject"
    np.testing.assert_allclose(rec.weights, [1 / (1 + math.exp(-1.0)), 1 / (1 + math.exp(1.0))])
    prop = none_ok.propose([_Demo("x")], 2, temperature=1.0, seeds=[0])[0]
    with pytest.raises(ValueError, match="weighting must be one of"):
        selection_log_weights(prop, "exact")
    with pytest.raises(ValueError, match="malformed must be one of"):
        selection_log_weights(prop, "joint", "drop")


def test_hand_computed_three_candidates():
    # log w = [1, 0, -1]: weights e, 1, 1/e over e + 1 + 1/e = 4.086161269.
    model = _Fixed(_traces(3), [-1.0, -2.0, -3.0], [-2.0, -2.0, -2.0])
    (rec,) = list(refine([_Demo("d0")], model, 3, seed=0))
    np.testing.assert_allclose(rec.log_w, [1.0, 0.0, -1.0])
    np.testing.assert_allclose(rec.weights, [0.665240956, 0.244728471, 0.090030573], atol=1e-9)
    assert rec.bound == pytest.approx(math.log(4.086161269) - math.log(3.0), abs=1e-9)
    assert rec.bound == pytest.approx(0.308993676, abs=1e-9)
    assert rec.ess == pytest.approx(1.958698653, abs=1e-9)
    assert rec.trace is rec.candidates[rec.index].trace and rec.drawn is rec.candidates[rec.index]
    # parity with a straightforward re-implementation of the inverse-CDF draw
    u = np.random.default_rng(derive_seed(0, "d0", "resample")).random()
    assert rec.index == int(np.searchsorted(np.cumsum(rec.weights), u * rec.weights.sum(), side="right"))


def test_derive_seed_is_sha256_of_seed_stream_id():
    expected = int.from_bytes(hashlib.sha256(b"7\x1fsample\x1fscene-1").digest()[:8], "big") >> 1
    assert derive_seed(7, "scene-1", "sample") == expected
    assert derive_seed(7, "scene-1", "sample") != derive_seed(7, "scene-1", "resample")
    assert derive_seed(7, "scene-1", "sample") != derive_seed(8, "scene-1", "sample")
    assert 0 <= expected < 2 ** 63


def test_resampling_frequencies_follow_weights():
    w = np.array([0.5, 0.0, 0.3, 0.2])
    draws = np.array([resample_index(w, np.random.default_rng(s)) for s in range(4000)])
    counts = np.bincount(draws, minlength=4) / len(draws)
    assert counts[1] == 0.0
    np.testing.assert_allclose(counts, w, atol=0.03)

    class _Top:  # the largest possible uniform draw, 1 - 2**-53
        def random(self):
            return 1.0 - 2.0 ** -53

    assert resample_index(np.array([0.7, 0.3, 0.0, 0.0]), _Top()) == 1


def test_each_demo_draws_with_its_own_rng():
    model = _Fixed(_traces(3), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])  # equal weights
    recs = list(refine([_Demo(f"id-{i}") for i in range(900)], model, 3, seed=4))
    counts = np.bincount([r.index for r in recs], minlength=3) / len(recs)
    np.testing.assert_allclose(counts, 1 / 3, atol=0.05)
    for r in recs[:20]:
        u = np.random.default_rng(derive_seed(4, r.demo_id, "resample")).random()
        assert r.index == int(u * 3)


def test_weights_finite_and_normalised_on_tabular():
    model = TabularModel("learned")
    for rec in refine(model.make_demos(50, seed=3), model, 16, seed=5):
        assert np.all(np.isfinite(rec.weights)) and rec.weights.sum() == pytest.approx(1.0, abs=1e-12)
        assert 1.0 - 1e-9 <= rec.ess <= 16 + 1e-9
        np.testing.assert_allclose(rec.log_w, rec.log_joint - rec.log_posterior)


def test_log_space_stability_with_huge_negative_log_probs():
    lp = np.array([-5000.0, -5001.0, -5010.0, -4999.5])
    lq = np.array([-30.0, -31.0, -29.0, -30.5])
    log_w, w, bound, ess = importance_weights(lp, lq)
    shifted = importance_weights(lp + 5000.0, lq)
    assert np.all(np.isfinite(w)) and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w, shifted[1], rtol=1e-12)
    assert bound == pytest.approx(shifted[2] - 5000.0, abs=1e-9)
    assert ess == pytest.approx(shifted[3], rel=1e-12)
    assert np.isfinite(bound) and bound < -4900


def test_neg_inf_log_joint_gets_zero_weight_and_is_never_drawn():
    model = _Fixed(_traces(3), [-1.0, -math.inf, -2.0], [-1.0, -1.0, -1.0])
    recs = list(refine([_Demo(f"d{i}") for i in range(300)], model, 3, seed=0))
    assert all(r.weights[1] == 0.0 and r.index != 1 for r in recs)
    d = recs[0].to_dict()
    assert d["log_joint"][1] is None and d["log_w"][1] is None
    json.dumps(d, allow_nan=False)
    back = RefineRecord.from_dict(json.loads(json.dumps(d)), ReasoningTrace.from_dict)
    assert back == recs[0] and back.log_joint[1] == -math.inf


@pytest.mark.parametrize(("lp", "lq", "match"), [
    ([-1.0, math.nan, -2.0], [-1.0, -1.0, -1.0], "log_joint has NaN"),
    ([-1.0, math.inf, -2.0], [-1.0, -1.0, -1.0], r"log_joint has NaN or \+inf"),
    ([-1.0, -1.0, -2.0], [-1.0, -math.inf, -1.0], "log_posterior is not finite"),
    ([-1.0, -1.0, -2.0], [-1.0, math.nan, -1.0], "log_posterior is not finite"),
    ([-math.inf] * 3, [-1.0, -1.0, -1.0], "all weights zero"),
])
def test_bad_log_probs_raise_naming_the_demo(lp, lq, match):
    with pytest.raises(ValueError, match=match) as exc:
        list(refine([_Demo("bad-demo")], _Fixed(_traces(3), lp, lq), 3, seed=0))
    assert "bad-demo" in str(exc.value)


def test_wrong_counts_and_k_raise():
    with pytest.raises(ValueError, match="returned 2 candidates, expected K=3"):
        list(refine([_Demo("x")], _Fixed(_traces(2), [0, 0], [0, 0]), 3, seed=0))
    with pytest.raises(ValueError, match="returned 2 candidates, expected K=3"):
        refine_one("x", _proposal(2, np.zeros(2), np.zeros(2)), 3, 0)
    with pytest.raises(ValueError, match=r"log_posterior has shape \(3,\), expected \(2,\)"):
        _proposal(2, np.zeros(2), np.zeros(3))
    for bad_k in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="K must be an integer"):
            list(refine([_Demo("x")], _Fixed(_traces(2), [0, 0], [0, 0]), bad_k, seed=0))
    with pytest.raises(ValueError, match="temperature"):
        list(refine([_Demo("x")], _Fixed(_traces(2), [0, 0], [0, 0]), 2, seed=0, temperature=0.0))


def test_duplicate_demo_ids_raise():
    with pytest.raises(ValueError, match="duplicate demonstration id 'a'"):
        list(refine([_Demo("a"), _Demo("a")], _Fixed(_traces(2), [0, 0], [0, 0]), 2, seed=0))


def test_k_equal_one_selects_the_only_candidate():
    model = TabularModel()
    for rec in refine(model.make_demos(10, seed=0), model, 1, seed=0):
        assert rec.index == 0 and rec.ess == pytest.approx(1.0) and rec.weights.tolist() == [1.0]
        assert rec.bound == pytest.approx(rec.log_w[0])


def _as_dicts(records):
    return {r.demo_id: r.to_dict() for r in records}


def test_same_refined_set_for_any_order_and_batch_size():
    model = TabularModel()
    demos = model.make_demos(40, seed=1)
    base = _as_dicts(refine(demos, model, 8, seed=11, batch_size=1))
    rng = np.random.default_rng(0)
    for batch_size in (1, 3, 16, 64):
        shuffled = [demos[i] for i in rng.permutation(len(demos))]
        assert _as_dicts(refine(shuffled, model, 8, seed=11, batch_size=batch_size)) == base
    assert _as_dicts(refine(demos[:13], model, 8, seed=11)) == {d.id: base[d.id] for d in demos[:13]}
    other = _as_dicts(refine(demos, model, 8, seed=12))
    assert other != base


def test_refine_is_lazy_and_does_not_mutate_inputs():
    model = TabularModel()
    demos = model.make_demos(5, seed=0)
    before = [d.to_dict() for d in demos]
    it = refine(iter(demos), model, 4, seed=0)
    first = next(it)
    assert first.demo_id == demos[0].id
    list(it)
    assert [d.to_dict() for d in demos] == before


def test_record_round_trip_and_read_only_arrays():
    model = TabularModel()
    rec = next(refine(model.make_demos(1, seed=0), model, 6, seed=0))
    blob = json.dumps(rec.to_dict(), allow_nan=False)
    back = RefineRecord.from_dict(json.loads(blob), ReasoningTrace.from_dict)
    assert back == rec and back.to_dict() == rec.to_dict()
    with pytest.raises(ValueError):
        rec.weights[0] = 1.0
    broken = json.loads(blob)
    broken["weights"] = broken["weights"][:-1]
    with pytest.raises(ValueError, match="field 'weights' has shape"):
        RefineRecord.from_dict(broken, ReasoningTrace.from_dict)
    del broken["index"]
    with pytest.raises(ValueError, match="missing fields \\['index'\\]"):
        RefineRecord.from_dict(broken, ReasoningTrace.from_dict)


def test_logsumexp_parity_with_scipy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 7)) * 300.0
    x[1, :] = -np.inf
    x[2, 3] = -np.inf
    for axis in (None, 0, 1):
        np.testing.assert_allclose(logsumexp(x, axis=axis), scipy.special.logsumexp(x, axis=axis), rtol=1e-12)
    assert logsumexp(np.array([-np.inf, -np.inf])) == -np.inf
    assert logsumexp(np.array([-5000.0, -5000.0])) == pytest.approx(-5000.0 + math.log(2.0))
