"""DTW: hand-computed values, the constant-offset law of the spec, and parity with the plain Python DP."""

from __future__ import annotations

import numpy as np
import pytest

from rbencore_nav.metrics.navitrace import reference as ref
from rbencore_nav.metrics.navitrace.dtw import dtw_distance


def test_hand_computed_small_case() -> None:
    # Local costs a0: [0, 1, 2], a1: [2, 1, 0]; D(2,3) = 0 + min(D(1,2)=1, D(2,2)=1, D(1,3)=3) = 1.
    a = np.array([[0.0, 0.0], [2.0, 0.0]])
    b = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert dtw_distance(a, b) == pytest.approx(1.0, abs=1e-12)
    assert dtw_distance(b, a) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(("n", "expected"), [(5, 50.0), (10, 100.0), (20, 200.0), (40, 400.0)])
def test_constant_10px_offset_grows_linearly(n: int, expected: float) -> None:
    a = np.column_stack([np.full(n, 300.0), np.linspace(900.0, 100.0, n)])
    b = a + np.array([10.0, 0.0])
    assert dtw_distance(a, b) == pytest.approx(expected, abs=1e-9)


def test_identical_is_zero_and_single_points() -> None:
    a = np.array([[1.0, 2.0], [3.0, 5.0], [7.0, 1.0]])
    assert dtw_distance(a, a) == 0.0
    assert dtw_distance([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(5.0)
    # One point against three: every cell of the single row is visited: 5 + 0 + 5.
    assert dtw_distance([[0.0, 0.0]], [[3.0, 4.0], [0.0, 0.0], [-3.0, -4.0]]) == pytest.approx(10.0)


def test_parity_with_python_dp_on_random_pairs() -> None:
    rng = np.random.default_rng(7)
    for _ in range(60):
        a = rng.uniform(0, 1500, (int(rng.integers(1, 41)), 2))
        b = rng.uniform(0, 1500, (int(rng.integers(1, 41)), 2))
        assert abs(dtw_distance(a, b) - ref.dtw(a, b)) <= 1e-9


def test_inputs_unchanged_and_lists_accepted() -> None:
    a = np.array([[0.0, 0.0], [1.0, 1.0]])
    b = np.array([[0.0, 1.0]])
    a0, b0 = a.copy(), b.copy()
    dtw_distance(a, b)
    assert np.array_equal(a, a0) and np.array_equal(b, b0)
    assert dtw_distance(a.tolist(), b.tolist()) == dtw_distance(a, b)


@pytest.mark.parametrize(("a", "b"), [(np.zeros((0, 2)), np.zeros((3, 2))), (np.zeros(4), np.zeros((3, 2))),
                                      (np.zeros((2, 2)), np.zeros((2, 3)))])
def test_bad_shapes_raise(a: np.ndarray, b: np.ndarray) -> None:
    with pytest.raises(ValueError, match="dtw_distance"):
        dtw_distance(a, b)


def test_nan_propagates() -> None:
    assert np.isnan(dtw_distance([[np.nan, 0.0], [1.0, 1.0]], [[0.0, 0.0], [1.0, 1.0]]))
