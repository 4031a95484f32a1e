"""Trajectory and reasoning parsers: hand cases, property tests, format_action round trip."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rbencore_nav.core.records import DRIVING_PRIMITIVES, ReasoningTrace
from rbencore_nav.encore.parse import (
    ParsedTrajectory,
    bracketed_list,
    count_parse_failures,
    parse_failure_summary,
    parse_reasoning,
    parse_trajectory,
)
from rbencore_nav.encore.sequences import format_action

PAPER = "[(0.05,4.55), (0.09,9.14), (0.12,12.84), (0.19,17.51), (0.22,22.14), (0.25,26.60)]"
PAPER_ARR = np.array([[0.05, 4.55], [0.09, 9.14], [0.12, 12.84], [0.19, 17.51], [0.22, 22.14], [0.25, 26.60]])


def test_parses_the_paper_action():
    r = parse_trajectory(f"<What is the driving plan?> STOP\n\nPlanned Trajectory:\n{PAPER}")
    assert not r.parse_failed and r.reason == ""
    np.testing.assert_array_equal(r.traj, PAPER_ARR)


def test_header_wins_over_earlier_lists():
    experience = "[(9.00,9.00), (9.00,9.00), (9.00,9.00), (9.00,9.00), (9.00,9.00), (9.00,9.00)]"
    r = parse_trajectory(f"<What is a similar past experience?>\n{experience}\nPlanned Trajectory:\n{PAPER}")
    np.testing.assert_array_equal(r.traj, PAPER_ARR)


def test_trailing_text_after_the_action_is_ignored():
    r = parse_trajectory(f"Planned Trajectory:\n{PAPER} hope this helps [1]")
    np.testing.assert_array_equal(r.traj, PAPER_ARR)


def test_an_answer_without_the_header_is_a_parse_failure():
    # a well-formed list in the reasoning (e.g. the Experience trajectory) is never taken as the action
    experience = "<What is a similar past experience?>\nMost similar experience, confidence 0.90:\n" + PAPER
    for text in (f"sure! {PAPER}", experience, PAPER):
        r = parse_trajectory(text)
        assert r.parse_failed and r.reason == "no 'Planned Trajectory:' header"
        np.testing.assert_array_equal(r.traj, np.zeros((6, 2)))


def test_list_of_lists_and_ints_accepted():
    r = parse_trajectory("Planned Trajectory:\n[[0, 1], [0, 2], [0, 3], [0, 4], [0, 5], [0, 6]]")
    np.testing.assert_array_equal(r.traj[:, 1], [1, 2, 3, 4, 5, 6])


@pytest.mark.parametrize("text, reason", [
    ("Planned Trajectory:\n", "no '[' found"),
    ("[(0.1,0.2), (0.3,0.4)", "unclosed '['"),
    ("[(0.1,0.2), (0.3,0.4)]", "expected 6 points, got 2"),
    ("[(0,1), (0,2), (0,3), (0,4), (0,5), (0,6), (0,7)]", "expected 6 points, got 7"),
    ("[(0,1), (0,2), (0,3), (0,4), (0,5), (0,6,7)]", "point 5 is not an (x, y) pair"),
    ("[(0,1), (0,2), (0,3), (0,4), (0,5), (0,1e999)]", "point 5 has a non-finite coordinate"),
    ("[(0,1), (0,2), (0,3), (0,4), (0,5), ('a',1)]", "point 5 has a non-numeric coordinate"),
    ("[(0,1), (0,2), (0,3), (0,4), (0,5), (True,1)]", "point 5 has a non-numeric coordinate"),
    ("[(UN,UN), (0,2), (0,3), (0,4), (0,5), (0,6)]", "not a literal list of points (ValueError)"),
    ("[__import__('os').system('echo hi')]", "not a literal list of points (ValueError)"),
])
def test_failures_give_zeros_flag_and_reason(text, reason):
    r = parse_trajectory(text if text.startswith("Planned Trajectory:") else f"Planned Trajectory:\n{text}")
    assert r.parse_failed and r.reason == reason
    np.testing.assert_array_equal(r.traj, np.zeros((6, 2)))


def test_traj_is_read_only_and_round_trips():
    r = parse_trajectory(f"Planned Trajectory:\n{PAPER}")
    with pytest.raises(ValueError):
        r.traj[0, 0] = 1.0
    back = ParsedTrajectory.from_dict(r.to_dict())
    assert back.parse_failed == r.parse_failed and np.array_equal(back.traj, r.traj)


def test_bracketed_list_matches_nesting():
    assert bracketed_list("x [[1, 2], [3]] y]") == "[[1, 2], [3]]"


def test_counts_and_summary():
    h = "Planned Trajectory:\n"
    results = [parse_trajectory(h + PAPER), parse_trajectory(h + "no"), parse_trajectory(h + "[1]"),
               parse_trajectory("no")]
    assert count_parse_failures(results) == 3
    s = parse_failure_summary(results)
    assert s == {"n": 4, "n_failed": 3, "failed_fraction": 0.75,
                 "reasons": {"expected 6 points, got 1": 1, "no '[' found": 1,
                             "no 'Planned Trajectory:' header": 1}}


def test_parse_reasoning_stops_at_action_header():
    text = ("<What is the driving plan?> MOVE FORWARD WITH A CONSTANT SPEED\n<What is the mission goal?> LEFT\n\n"
            f"Planned Trajectory:\n{PAPER}\n<What is the mission goal?> RIGHT")
    trace = parse_reasoning(text, DRIVING_PRIMITIVES)
    assert trace == ReasoningTrace((("Driving Plan", "MOVE FORWARD WITH A CONSTANT SPEED"), ("Mission Goal", "LEFT")))
    assert parse_reasoning(f"Planned Trajectory:\n{PAPER}", DRIVING_PRIMITIVES).steps == ()


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.characters(codec="utf-8"), max_size=300)
       | st.text(alphabet="[](),.-0123456789eE \nPlanedTjctory:", max_size=200))
def test_arbitrary_text_never_raises(text):
    r = parse_trajectory(text)
    assert r.traj.shape == (6, 2) and np.isfinite(r.traj).all()
    if r.parse_failed:
        assert r.reason and not r.traj.any()
    else:
        assert r.reason == ""


_coord = st.floats(min_value=-80.0, max_value=80.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(_coord, _coord), min_size=6, max_size=6))
def test_format_action_round_trip(points):
    action = np.array(points)
    r = parse_trajectory(format_action(action, "driving"))
    assert not r.parse_failed
    assert np.abs(r.traj - action).max() <= 0.005 + 1e-9
