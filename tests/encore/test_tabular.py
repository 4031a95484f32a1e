"""Tests for the exact tabular reasoning model."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rbencore_nav.core.records import ReasoningTrace
from rbencore_nav.encore.tabular import (
    TABULAR_PRESETS,
    TabularConfig,
    TabularDemo,
    TabularModel,
    TabularPrimitive,
)


def _tiny(tilt=0.0):
    cfg = TabularConfig(primitives=(TabularPrimitive("a", expert_gain=1.0, text="A"),), n_contexts=1,
                        n_actions=2, dropout=0.25, base_logit=0.5, expert_prob=0.8, posterior_tilt=tilt)
    return TabularModel(cfg)


def test_tiny_model_hand_computed():
    m = _tiny()
    demo = TabularDemo("t", 0, 0)  # expert action of context 0 is action 0
    empty, with_a = m.traces
    assert empty.strategy == frozenset() and with_a.steps == (("a", "A"),)
    # p(Z={a}) = 0.75, p(Z={}) = 0.25; p(A=0 | {a}) = sigmoid(1.5), p(A=0 | {}) = sigmoid(0.5).
    expected = [math.log(0.25) - math.log1p(math.exp(-0.5)), math.log(0.75) - math.log1p(math.exp(-1.5))]
    np.testing.assert_allclose(m.log_joint(demo, [empty, with_a]), expected, rtol=1e-12)
    np.testing.assert_allclose(m.log_posterior(demo, [empty, with_a]), [math.log(0.25), math.log(0.75)])
    # exact information benefit: 0.8 * log(s(1.5)/s(0.5)) + 0.2 * log(s(-1.5)/s(-0.5)), s = sigmoid
    s = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
    di = 0.8 * math.log(s(1.5) / s(0.5)) + 0.2 * math.log(s(-1.5) / s(-0.5))
    assert m.exact_delta_i("a") == pytest.approx(di, abs=1e-12)
    assert m.exact_delta_i("a") == pytest.approx(0.072664, abs=1e-6)


def test_tables_are_normalised_and_tilt_zero_is_the_dropout_prior():
    m = TabularModel()
    np.testing.assert_allclose(np.exp(m.log_prior_z).sum(), 1.0)
    np.testing.assert_allclose(np.exp(m.log_lik).sum(axis=-1), 1.0)
    np.testing.assert_allclose(np.exp(m.log_q).sum(axis=-1), 1.0)
    np.testing.assert_allclose(np.exp(m.log_data).sum(axis=-1), 1.0)
    np.testing.assert_allclose(m.log_q, np.broadcast_to(m.log_prior_z, m.log_q.shape), atol=1e-12)
    # each primitive included with probability 1 - d under q
    q_incl = np.exp(m.log_q[2, 1]) @ m.masks
    np.testing.assert_allclose(q_incl, 1 - m.config.dropout, atol=1e-12)


def test_tilt_one_is_the_exact_posterior_so_weights_are_constant():
    m = TabularModel(TabularConfig(posterior_tilt=1.0))
    demo = TabularDemo("x", 3, 2)
    traces = m.sample_posterior(demo, 20, seed=0)
    log_w = m.log_joint(demo, traces) - m.log_posterior(demo, traces)
    log_evidence = np.log(np.sum(np.exp(m.log_prior_z + m.log_lik[3, :, 2])))
    np.testing.assert_allclose(log_w, log_evidence, atol=1e-12)


def test_sampling_is_seeded_and_matches_q():
    m = TabularModel("learned")
    demo = TabularDemo("x", 4, 0)
    a = m.sample_posterior(demo, 5000, seed=3)
    assert a == m.sample_posterior(demo, 5000, seed=3)
    assert a != m.sample_posterior(demo, 5000, seed=4)
    freq = np.bincount(m.strategy_index(a), minlength=len(m.traces)) / len(a)
    np.testing.assert_allclose(freq, np.exp(m.log_q[4, 0]), atol=0.02)
    sharp = TabularModel(TabularConfig(dropout=0.3, posterior_tilt=0.5))  # unique mode (no ties)
    hot = sharp.sample_posterior(demo, 2000, seed=3, temperature=1e-3)
    assert set(sharp.strategy_index(hot).tolist()) == {int(np.argmax(sharp.log_q[4, 0]))}


def test_exact_delta_i_matches_brute_force_kl_definition():
    m = TabularModel("learned")
    cfg = m.config
    for r, name in enumerate(m.names):
        total = 0.0
        for c in range(cfg.n_contexts):
            p_data = np.exp(m.log_data[c])
            lik = {True: np.zeros(cfg.n_actions), False: np.zeros(cfg.n_actions)}
            mass = {True: 0.0, False: 0.0}
            for bits in itertools.product([0, 1], repeat=len(m.names)):
                pz = np.prod([1 - cfg.dropout if b else cfg.dropout for b in bits])
                s = sum(b << i for i, b in enumerate(bits))
                lik[bool(bits[r])] += pz * np.exp(m.log_lik[c, s])
                mass[bool(bits[r])] += pz
            p_in, p_out = lik[True] / mass[True], lik[False] / mass[False]
            kl = lambda p, q: float(np.sum(p * np.log(p / q)))  # noqa: E731
            total += kl(p_data, p_out) - kl(p_data, p_in)
        assert m.exact_delta_i(name) == pytest.approx(total / cfg.n_contexts, abs=1e-12)


def test_delta_i_signs_and_refined_preference_identity():
    m = TabularModel()
    di = {n: m.exact_delta_i(n) for n in m.names}
    assert di["strong"] > di["weak"] > 0.05
    assert di["null"] == pytest.approx(0.0, abs=1e-12)
    assert di["distractor"] < -0.05
    demos = m.make_demos(200, seed=0)
    warm = math.log((1 - m.config.dropout) / m.config.dropout)
    for n in m.names:
        assert m.exact_refined_log_odds(n) == pytest.approx(di[n] + warm, abs=1e-12)
        assert m.exact_refined_log_odds(n, demos) == pytest.approx(m.exact_delta_i(n, demos) + warm, abs=1e-12)
    assert m.exact_refined_frequency("null") == pytest.approx(1 - m.config.dropout, abs=1e-12)
    assert m.exact_refined_frequency("strong") > 1 - m.config.dropout > m.exact_refined_frequency("distractor")


def test_make_demos_follow_the_data_distribution():
    m = TabularModel()
    demos = m.make_demos(6000, seed=1)
    assert demos == m.make_demos(6000, seed=1) and len({d.id for d in demos}) == 6000
    c = np.array([d.context for d in demos])
    a = np.array([d.action for d in demos])
    np.testing.assert_allclose(np.bincount(c) / len(c), 1 / 6, atol=0.02)
    expert = np.mean(a == c % m.config.n_actions)
    assert expert == pytest.approx(m.config.expert_prob, abs=0.02)


def test_config_round_trip_presets_and_validation():
    cfg = TABULAR_PRESETS.get("learned")
    assert TabularConfig.from_dict(cfg.to_dict()) == cfg
    assert TabularConfig.from_dict({"dropout": 0.3}) == TabularConfig(dropout=0.3)
    assert TabularModel("proposition").config == TabularConfig()
    with pytest.raises(KeyError, match="valid: proposition, learned"):
        TabularModel("nope")
    with pytest.raises(ValueError, match="unknown fields \\['dropuot'\\]"):
        TabularConfig.from_dict({"dropuot": 0.3})
    with pytest.raises(ValueError, match="dropout=1.0"):
        TabularConfig(dropout=1.0)
    with pytest.raises(ValueError, match="uniquely named"):
        TabularConfig(primitives=(TabularPrimitive("a"), TabularPrimitive("a")))
    d = TabularDemo("z", 1, 2)
    assert TabularDemo.from_dict(d.to_dict()) == d


def test_bad_demo_and_foreign_trace_raise():
    m = TabularModel()
    with pytest.raises(ValueError, match="tabular demo 'far'"):
        m.log_joint(TabularDemo("far", 99, 0), [m.traces[0]])
    with pytest.raises(KeyError, match="outside"):
        m.log_posterior(TabularDemo("ok", 0, 0), [ReasoningTrace((("Terrain", "x"),))])
    with pytest.raises(KeyError, match="unknown tabular primitive 'x'"):
        m.exact_delta_i("x")
    # equal traces that are not the model's own objects are looked up by strategy
    copy = ReasoningTrace.from_dict(m.traces[5].to_dict())
    assert m.strategy_index([copy]).tolist() == [5]


def test_render_uses_xml_tags():
    m = _tiny()
    assert m.render(m.traces[1]) == "<a>\nA\n</a>"
