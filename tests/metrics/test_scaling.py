"""Tests for the K-scaling fit y = (a/K)^b + c."""

from __future__ import annotations

import numpy as np
import pytest

from rbencore_nav.metrics.scaling import ScalingFit, degeneracies, fit_k_scaling, scaling_law, unfitted

K_PAPER = np.array([1, 2, 4, 8, 12, 16, 32], dtype=float)


def test_recovers_paper_law_noise_free():
    y = (3.65 / K_PAPER) ** 1.65 + 0.25
    fit = fit_k_scaling(K_PAPER, y)
    assert fit.a == pytest.approx(3.65, abs=1e-6)
    assert fit.b == pytest.approx(1.65, abs=1e-6)
    assert fit.c == pytest.approx(0.25, abs=1e-6)
    assert fit.r2 == pytest.approx(1.0, abs=1e-12)
    assert fit.ci == {} and fit.n_k == 7 and fit.n_points == 7


def test_noisy_repeats_within_ci_and_deterministic():
    rng = np.random.default_rng(3)
    k = np.repeat(K_PAPER, 6)
    y = scaling_law(k, 3.65, 1.65, 0.25) + rng.normal(0.0, 0.01, k.size)
    fit = fit_k_scaling(k, y, n_boot=150, seed=1)
    for name, true in (("a", 3.65), ("b", 1.65), ("c", 0.25)):
        lo, hi = fit.ci[name]
        assert lo <= true <= hi, (name, lo, hi)
        assert lo < getattr(fit, name) < hi
    again = fit_k_scaling(k, y, n_boot=150, seed=1)
    assert again.ci == fit.ci
    lo, hi = fit.predict_band(np.array([2.0, 16.0]))
    assert (lo < hi).all()


def test_predict_and_roundtrip():
    fit = ScalingFit(a=3.65, b=1.65, c=0.25, r2=1.0, n_points=7, n_k=7, ci={"a": (3.0, 4.0)})
    # (3.65/1)^1.65 + 0.25 by hand: exp(1.65*ln 3.65) = 8.4525...
    assert fit.predict(1.0) == pytest.approx(3.65 ** 1.65 + 0.25)
    assert fit.predict(np.array([3.65]))[0] == pytest.approx(1.25)
    back = ScalingFit.from_dict(fit.to_dict())
    assert back == fit
    with pytest.raises(ValueError, match="> 0"):
        fit.predict(0.0)


@pytest.mark.parametrize(("k", "y", "match"), [
    ([1, 2, 1, 2], [1, 2, 3, 4], "3 distinct K"),
    ([0, 1, 2], [1, 2, 3], "> 0"),
    ([1, 2, 4], [1, np.nan, 3], "finite"),
    ([1, 2, np.inf], [1, 2, 3], "finite"),
    ([1, 2, 4], [1, 2], "equal length"),
])
def test_bad_input(k, y, match):
    with pytest.raises(ValueError, match=match):
        fit_k_scaling(k, y)


def test_inputs_unchanged():
    k = K_PAPER.copy()
    y = scaling_law(k, 2.0, 1.0, 0.1)
    y0 = y.copy()
    fit_k_scaling(k, y)
    np.testing.assert_array_equal(k, K_PAPER)
    np.testing.assert_array_equal(y, y0)


K5 = np.array([1.0, 2.0, 4.0, 8.0, 16.0])


@pytest.mark.parametrize(("y", "popt", "flags"), [
    (np.full(5, 2.0), (1.0, 1.0, 2.0), ("zero_variance",)),
    (K5.copy(), (1.0, 1.0, 0.0), ("not_decreasing",)),  # y = K rises; popt is only judged, not fitted here
    (1.0 / K5, (1e-12, 1.0, 0.0), ("flat_fit", "at_bound")),  # (1e-12/K)^1 spans < 1e-6 of y's 0.94 range
    (1.0 / K5, (1.0, 1e-10, 0.0), ("flat_fit", "at_bound")),  # b at its bound: the curve is constant
    (1.0 / K5, (1.7e7, 0.01, 0.0), ("at_bound",)),  # a > 1e6 * max K = 1.6e7
    (1.0 / K5, (1.0, 1.0, 0.0), ()),  # the exact law
])
def test_degeneracies_by_hand(y, popt, flags):
    assert degeneracies(K5, y, popt) == flags


def test_few_distinct_k_and_failed_fits_are_flagged():
    assert degeneracies(np.array([1.0, 2.0, 4.0]), np.array([1.0, 0.5, 0.25]), (1.0, 1.0, 0.0)) == ("few_k",)
    fit = fit_k_scaling([1, 2, 4], [3.0, 2.0, 1.5])  # 3 points, 3 parameters: exact (R2 = 1) and meaningless
    assert fit.r2 == pytest.approx(1.0) and fit.degenerate == ("few_k",)
    failed = unfitted([1, 2, 4, 4])
    assert (failed.n_points, failed.n_k, failed.degenerate) == (4, 3, ("no_convergence",))
    d = failed.to_dict()
    assert (d["a"], d["b"], d["c"], d["r2"]) == (None, None, None, None)


def test_constant_y_serialises_r2_as_null():
    fit = fit_k_scaling(K5, np.full(5, 1.0))
    assert np.isnan(fit.r2) and fit.degenerate == ("zero_variance",)
    d = fit.to_dict()
    assert d["r2"] is None and d["degenerate"] == ["zero_variance"]
    back = ScalingFit.from_dict(d)
    assert np.isnan(back.r2) and back.degenerate == ("zero_variance",)


# --- each refusal pinned through fit_k_scaling itself --------------------------------------------------------


def test_refusal_zero_variance_draws_nothing():
    fit = fit_k_scaling([1, 2, 4, 8], [0.3] * 4)
    assert fit.degenerate == ("zero_variance",) and not fit.ok
    assert all(np.isnan(v) for v in (fit.a, fit.b, fit.c, fit.r2)) and fit.ci_method == "none: refused (zero variance)"
    assert fit_k_scaling([1, 2, 4], [0.3] * 3).degenerate == ("zero_variance", "few_k")


def test_refusal_few_k_three_points():
    fit = fit_k_scaling([1, 2, 4], [4.5, 2.5, 1.5])  # exactly 4/K + 0.5: interpolated, R2 = 1, still flagged
    assert fit.degenerate == ("few_k",) and fit.r2 == pytest.approx(1.0) and not fit.to_dict()["ok"]


def test_refusal_fewer_than_three_k_is_an_input_error():
    with pytest.raises(ValueError, match="need at least 3 distinct K values to fit 3 parameters, got 2"):
        fit_k_scaling([1, 2, 1, 2], [1.0, 0.5, 1.1, 0.6])


def test_refusal_at_bound_for_a_logarithmic_decline():
    # y = -ln K is the b -> 0, a -> inf limit of (a/K)^b + c: a runs off beyond 1e6 x max K
    k = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    fit = fit_k_scaling(k, -np.log(k))
    assert "at_bound" in fit.degenerate and not fit.ok


def test_refusal_no_convergence(monkeypatch):
    import rbencore_nav.metrics.scaling as scaling

    def fail(*args):
        raise RuntimeError("Optimal parameters not found")

    monkeypatch.setattr(scaling, "_curve_fit", fail)
    with pytest.raises(RuntimeError, match="did not converge"):
        fit_k_scaling(K5, 1.0 / K5)
    assert unfitted(K5).degenerate == ("no_convergence",) and not unfitted(K5).ok


def test_sound_fit_is_ok():
    fit = fit_k_scaling(K5, 4.0 / K5 + 0.5)
    assert fit.ok and fit.to_dict()["ok"] is True and fit.degenerate == ()
