"""Action formats: the constant-velocity reference read from the context, encode / decode, rendering, parsing."""

import numpy as np
import pytest

from rbencore_nav.core.records import Context, Demonstration
from rbencore_nav.encore.action_format import cv_reference, decode_action, encode_action
from rbencore_nav.encore.parse import parse_trajectory
from rbencore_nav.encore.sequences import render

VEL = " - Velocity (vx,vy): (-0.50,12.25)\nHistorical Trajectory (last 2 seconds): [(0.0,-8.0), (0.0,-6.0), (0.0,-4.0), (0.0,-2.0)]"
ACTION = np.array([[0.0, 12.0], [-0.5, 24.0], [-1.0, 36.5], [-1.5, 49.0], [-2.0, 61.0], [-2.5, 73.5]])


def _demo(text: str) -> Demonstration:
    return Demonstration("d1", "driving", Context(text=text), ACTION.copy())


def test_reference_from_velocity_line_is_k_times_velocity():
    ref = cv_reference(_demo(VEL))
    np.testing.assert_allclose(ref, [[-0.5 * k, 12.25 * k] for k in range(1, 7)])


def test_reference_from_history_when_no_velocity_line():
    # the last history point is the position 0.5 s ago: (0, -2) -> 2 m per step forward
    ref = cv_reference(_demo("Historical Trajectory (last 2 seconds): [(0.0,-8.0), (0.0,-6.0), (0.0,-4.0), (0.4,-2.0)]"))
    np.testing.assert_allclose(ref, [[-0.4 * k, 2.0 * k] for k in range(1, 7)])


def test_reference_refused_without_velocity_or_history():
    with pytest.raises(ValueError, match="'d1'.*Velocity"):
        cv_reference(_demo("nothing here"))


def test_encode_decode_round_trip_and_values():
    d = _demo(VEL)
    enc = encode_action(ACTION, d, "cv_offset")
    # waypoint 1: (0, 12) - (-0.5, 12.25) = (0.5, -0.25); waypoint 6: (-2.5, 73.5) - (-3, 73.5) = (0.5, 0)
    np.testing.assert_allclose(enc[0], [0.5, -0.25])
    np.testing.assert_allclose(enc[5], [0.5, 0.0])
    np.testing.assert_allclose(decode_action(enc, d, "cv_offset"), ACTION)
    np.testing.assert_array_equal(encode_action(ACTION, d, "metres"), ACTION)
    with pytest.raises(ValueError, match="unknown action format"):
        encode_action(ACTION, d, "feet")


def test_navigation_refuses_cv_offset():
    nav = Demonstration("n", "navigation", Context(task="go"), np.array([[0.5, 0.9], [0.5, 0.5]]))
    with pytest.raises(ValueError, match="driving only"):
        encode_action(nav.action, nav, "cv_offset")


def test_rendered_answer_parses_back_to_metres():
    d = _demo(VEL)
    seq = render(d, None, "noreason", (), action_format="cv_offset")
    assert "offset from constant velocity" in seq.prompt
    assert "(0.50,-0.25)" in seq.completion  # the first offset, two decimals
    parsed = parse_trajectory(seq.completion)
    assert not parsed.parse_failed
    np.testing.assert_allclose(decode_action(parsed.traj, d, "cv_offset"), ACTION, atol=0.005)
    metres = render(d, None, "noreason", ())
    assert "(0.00,12.00)" in metres.completion and "offset" not in metres.prompt
