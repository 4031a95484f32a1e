"""Tests for primitive statistics and the paper's Proposition (App. B) / refined preference (App. C)."""

from __future__ import annotations

import json
import math
from functools import lru_cache

import numpy as np
import pytest

from rbencore_nav.core.records import ReasoningTrace
from rbencore_nav.encore.refine import Candidate, RefineRecord, importance_weights, refine
from rbencore_nav.encore.stats import demo_log_ratios, primitive_stats
from rbencore_nav.encore.tabular import TabularConfig, TabularModel

N_DEMOS = 1500
KS = (2, 8, 64)


def _rec(demo_id, strategies, w, index, action=None):
    cands = tuple(Candidate(ReasoningTrace(tuple((n, f"{n} words here") for n in s))) for s in strategies)
    lp = np.log(np.asarray(w, dtype=float)) if not isinstance(w, np.ndarray) else w
    lq = np.zeros(len(cands))
    la = np.zeros(len(cands)) if action is None else np.asarray(action, dtype=float)
    with np.errstate(divide="ignore"):
        log_w, weights, bound, ess = importance_weights(lp, lq, demo_id)
    return RefineRecord(demo_id, cands, lp, lq, la, log_w, weights, index, bound, ess)


def _hand_records():
    return [
        _rec("d1", [["a"], ["a", "b"], ["b"], []], [0.4, 0.2, 0.1, 0.3], index=1),
        _rec("d2", [["a"], ["a"], ["a", "b"]], [0.5, 0.25, 0.25], index=0),
    ]


def test_hand_computed_statistics():
    st = primitive_stats(_hand_records(), ["a", "b"])
    a, b = st["a"], st["b"]
    # a: d1 mean w with a = 0.3, without = 0.2 -> log 1.5; d2 has no candidate without a -> skipped.
    assert a.delta_i == pytest.approx(math.log(1.5), abs=1e-12)
    assert a.weighted_log_odds == pytest.approx(math.log(0.6 / 0.4), abs=1e-12)
    assert (a.n_used, a.n_one_side_empty, a.n_zero_weight_side) == (1, 1, 0)
    # b: d1 log(0.15 / 0.35); d2 log(0.25 / 0.375); odds d1 log(0.3 / 0.7), d2 log(0.25 / 0.75).
    assert b.delta_i == pytest.approx((math.log(0.15 / 0.35) + math.log(0.25 / 0.375)) / 2, abs=1e-12)
    assert b.delta_i == pytest.approx(-0.626381, abs=1e-6)
    assert b.weighted_log_odds == pytest.approx((math.log(0.3 / 0.7) + math.log(1 / 3)) / 2, abs=1e-12)
    assert b.n_used == 2
    assert a.freq_candidates == pytest.approx(5 / 7) and b.freq_candidates == pytest.approx(3 / 7)
    assert a.freq_refined == 1.0 and b.freq_refined == 0.5
    assert a.refined_log_odds == math.inf and b.refined_log_odds == pytest.approx(0.0)
    assert a.candidate_log_odds == pytest.approx(math.log(5 / 2))
    assert st.n_demos == 2 and st.n_candidates == 7
    assert st.length_unit is None and st.mean_length_refined is None
    d = st.to_dict()
    assert d["primitives"][0]["refined_log_odds"] is None
    json.dumps(d, allow_nan=False)


def test_default_names_sorted_and_unknown_name_lookup():
    st = primitive_stats(_hand_records())
    assert [p.name for p in st.primitives] == ["a", "b"]
    with pytest.raises(KeyError, match="no statistics for primitive 'c'"):
        st["c"]
    with pytest.raises(ValueError, match="at least one refine record"):
        primitive_stats([])


def test_zero_weight_side_is_counted_not_averaged():
    lp = np.array([-np.inf, 0.0, -1.0])
    recs = [_rec("z", [["a"], [], ["b"]], lp, index=1)]
    st = primitive_stats(recs, ["a", "b"])
    assert (st["a"].n_used, st["a"].n_zero_weight_side) == (0, 1) and math.isnan(st["a"].delta_i)
    assert st["b"].n_used == 1 and st["b"].delta_i == pytest.approx(-1.0 - math.log(0.5 * (0 + 1)), abs=1e-12)


def test_demo_log_ratios_is_shift_invariant_in_log_space():
    member = np.array([[True, False], [False, True], [True, True]])
    log_w = np.array([-5000.0, -5001.0, -5003.0])
    d1, o1, s1 = demo_log_ratios(log_w, member)
    d2, o2, s2 = demo_log_ratios(log_w + 5000.0, member)
    np.testing.assert_allclose(d1, d2, atol=1e-9)
    np.testing.assert_allclose(o1, o2, atol=1e-9)
    assert s1.tolist() == [0, 0] and np.all(np.isfinite(d1))


def test_lengths_in_chars_and_tokens():
    recs = _hand_records()
    render = lambda t: " ".join(txt for _, txt in t.steps)  # noqa: E731
    st = primitive_stats(recs, render_fn=render)
    # refined: d1 {a, b} -> "a words here b words here" (25 chars); d2 {a} -> 12 chars.
    assert st.length_unit == "chars" and st.mean_length_refined == pytest.approx((25 + 12) / 2)
    tok = primitive_stats(recs, render_fn=render, length_fn=lambda s: len(s.split()))
    assert tok.length_unit == "tokens" and tok.mean_length_refined == pytest.approx((6 + 3) / 2)
    # candidates: d1 3, 6, 3, 0 words; d2 3, 3, 6 words
    assert tok.mean_length_candidates == pytest.approx(24 / 7)
    with pytest.raises(ValueError, match="length_fn needs render_fn"):
        primitive_stats(recs, length_fn=len)


@lru_cache(maxsize=None)
def _run(dropout: float, tilt: float, k: int):
    model = TabularModel(TabularConfig(dropout=dropout, posterior_tilt=tilt))
    demos = model.make_demos(N_DEMOS, seed=2024)
    return model, demos, primitive_stats(refine(demos, model, k, seed=7), model.names)


def test_delta_i_estimate_matches_exact_information_benefit():
    model, demos, st = _run(0.5, 0.0, 64)
    for name in model.names:
        exact = model.exact_delta_i(name, demos)
        assert st[name].delta_i == pytest.approx(exact, abs=0.03), name
        assert st[name].n_used == N_DEMOS
        # and the demo-set value is close to the population KL definition
        assert exact == pytest.approx(model.exact_delta_i(name), abs=0.05)
    assert abs(st["null"].delta_i) < 0.02


@pytest.mark.parametrize("dropout", [0.5, 0.3])
def test_proposition_refined_log_odds_approach_information_benefit_plus_warmstart(dropout):
    warm = math.log((1 - dropout) / dropout)
    errors = {}
    for k in KS:
        model, demos, st = _run(dropout, 0.0, k)
        errors[k] = {n: abs(st[n].weighted_log_odds - (model.exact_delta_i(n, demos) + warm)) for n in model.names}
    # the error shrinks with K (mean and worst case over the primitives) and is small at K = 64
    mean_err = [float(np.mean(list(errors[k].values()))) for k in KS]
    max_err = [max(errors[k].values()) for k in KS]
    assert mean_err[0] > mean_err[1] > mean_err[2], mean_err
    assert max_err[0] > max_err[1] > max_err[2], max_err
    for name in model.names:
        assert errors[64][name] < 0.06, (name, errors[64])


@pytest.mark.parametrize("dropout", [0.5, 0.3])
def test_refined_frequencies_uninformative_stays_informative_rises_distracting_falls(dropout):
    keep = 1 - dropout
    for k in KS:
        model, demos, st = _run(dropout, 0.0, k)
        assert st["null"].freq_refined == pytest.approx(keep, abs=0.04), k
        for name in model.names:
            assert st[name].freq_candidates == pytest.approx(keep, abs=0.02)
    model, demos, st = _run(dropout, 0.0, 64)
    assert st["strong"].freq_refined > st["weak"].freq_refined > keep + 0.02
    assert st["distractor"].freq_refined < keep - 0.03
    for name in model.names:
        assert st[name].freq_refined == pytest.approx(model.exact_refined_frequency(name, demos), abs=0.04)
    assert 0.9 * 64 > st.mean_ess > 0.5 * 64


def test_learned_proposal_biases_delta_i_but_sir_still_reaches_the_exact_posterior():
    model, demos, st = _run(0.5, 0.5, 64)
    for name in model.names:
        target = model.exact_refined_log_odds(name, demos)
        assert st[name].weighted_log_odds == pytest.approx(target, abs=0.06), name
    # the Proposition's assumption q(Z_R | C, A) = 1 - d fails here, and so does the Delta I estimate
    assert st["strong"].freq_candidates > 0.55
    assert st["strong"].delta_i < model.exact_delta_i("strong", demos) - 0.2


def test_term_differences_and_health_counts_by_hand():
    # d1: candidates {a}, {a,b}, {b}, {} with action terms 1, 2, 3, 4 and joint log w = log 0.4, log 0.2, ...
    w = [0.4, 0.2, 0.1, 0.3]
    rec = _rec("d1", [["a"], ["a", "b"], ["b"], []], w, index=3, action=[1.0, 2.0, 3.0, 4.0])
    st = primitive_stats([rec], ["a", "b"])
    # action term: a -> mean(1, 2) - mean(3, 4) = -2; b -> mean(2, 3) - mean(1, 4) = 0
    assert st["a"].action_term_diff == pytest.approx(-2.0) and st["b"].action_term_diff == pytest.approx(0.0)
    # reasoning term = log w - action (log q = 0): a -> mean(log .4 - 1, log .2 - 2) - mean(log .1 - 3, log .3 - 4)
    ra = (math.log(0.4) - 1 + math.log(0.2) - 2) / 2 - (math.log(0.1) - 3 + math.log(0.3) - 4) / 2
    assert st["a"].reasoning_term_diff == pytest.approx(ra, abs=1e-12)
    assert st["a"].action_term_diff + st["a"].reasoning_term_diff == pytest.approx(
        (math.log(0.4) + math.log(0.2)) / 2 - (math.log(0.1) + math.log(0.3)) / 2, abs=1e-12)
    assert st.mean_action_term == pytest.approx(2.5)
    assert st.n_well_formed == 4 and st.n_hit_cap == 0 and st.n_drawn_empty == 1 and st.n_drawn_malformed == 0
    d = st.to_dict()
    assert d["primitives"][0]["action_term_diff"] == pytest.approx(-2.0) and d["degenerate"] is True
