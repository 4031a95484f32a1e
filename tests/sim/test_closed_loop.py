"""Closed-loop harness: history construction, batching, tracking, sanity ordering of planners."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbencore_nav.datasets.highway.frames import world_to_ego
from rbencore_nav.sim.closed_loop import format_table, run_closed_loop
from rbencore_nav.sim.planners import (
    PLANNERS,
    ConstantVelocityPlanner,
    ExpertPlanner,
    ModelPlanner,
    PlanOutput,
    get_planner,
)
from rbencore_nav.sim.tracking import lookahead_point, planned_speed, pure_pursuit_steering

pytest.importorskip("highway_env")


class Recording(ConstantVelocityPlanner):
    """Constant velocity that records every batch it is given."""

    def __init__(self) -> None:
        self.batches = []

    def plan_batch(self, observations):
        self.batches.append(list(observations))
        return super().plan_batch(observations)


def test_tracking_helpers_hand_cases():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    np.testing.assert_allclose(lookahead_point(path, np.array([2.0, 0.0]), 6.0), [8.0, 0.0])
    np.testing.assert_allclose(lookahead_point(path, np.array([18.0, 0.0]), 6.0), [24.0, 0.0])  # extended
    assert pure_pursuit_steering(np.zeros(2), 0.0, 20.0, np.array([10.0, 1.0]), 5.0, 10.0) > 0  # right = +y
    assert pure_pursuit_steering(np.zeros(2), 0.0, 20.0, np.array([10.0, 0.0]), 5.0, 10.0) == 0.0
    plan = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [40.0, 0.0], [50.0, 0.0], [60.0, 0.0]])
    assert planned_speed(plan, 18.0, 0.0) == 18.0 and planned_speed(plan, 18.0, 0.5) == 20.0


def test_history_last_point_is_previous_position_and_batches(tmp_path):
    planner = Recording()
    report = run_closed_loop(planner, n_episodes=2, seed=1, duration_s=2.0)
    assert len(planner.batches[0]) == 2  # all live episodes in one call
    assert report.counts["n_plans"] == sum(len(b) for b in planner.batches)
    first = planner.batches[0][0]
    v = first.state.speed
    np.testing.assert_allclose(first.history[:, 1], [-2.0 * v, -1.5 * v, -1.0 * v, -0.5 * v], atol=1e-6)
    np.testing.assert_allclose(first.history[:, 0], 0.0, atol=1e-6)
    by_ep = {}
    for batch in planner.batches:
        for obs in batch:
            by_ep.setdefault(obs.episode, []).append(obs)
    # every episode is planned once per 0.5 s until it ends: 4 plans (t = 0, 0.5, 1, 1.5) unless it crashed
    episodes = report.to_dict()["episodes"]
    assert sorted(by_ep) == [0, 1] and [len(by_ep[e]) for e in (0, 1)] == [ep["n_plans"] for ep in episodes]
    assert all(ep["n_plans"] == 4 for ep in episodes if not ep["crashed"]) and not episodes[0]["crashed"]
    for seq in by_ep.values():
        for prev, obs in zip(seq[:-1], seq[1:], strict=True):
            expect = world_to_ego(prev.position, obs.position, obs.road_heading)
            np.testing.assert_allclose(obs.history[-1], expect, atol=1e-9)
            assert np.linalg.norm(obs.history[-1]) > 1.0  # not "now"
    seq = by_ep[0]  # 4 plans: the second-to-last history point of the third plan is the first plan's position
    np.testing.assert_allclose(seq[2].history[-2], world_to_ego(seq[0].position, seq[2].position, seq[2].road_heading),
                               atol=1e-9)


def test_expert_crashes_far_less_than_constant_velocity():
    reports = [run_closed_loop(p, n_episodes=4, seed=0, duration_s=8.0)
               for p in (ExpertPlanner(), ConstantVelocityPlanner())]
    expert, cv = reports
    assert cv.summary["crash_rate"] >= 0.75
    assert expert.summary["crash_rate"] <= cv.summary["crash_rate"] - 0.5
    assert expert.summary["survival_s"] > cv.summary["survival_s"]
    assert expert.summary["progress_m"] > 0 and expert.counts["n_parse_failures"] == 0
    blob = json.loads(json.dumps(expert.to_dict()))
    assert blob["params"]["planner"] == "expert" and blob["env"]["versions"]["highway-env"]
    assert "expert" in format_table(reports) and "constant-velocity" in format_table(reports)


def test_model_planner_uses_demo_context_and_counts_parse_failures(tmp_path):
    seen = []

    def predict_fn(demos):
        seen.extend(demos)
        return [PlanOutput(np.zeros((6, 2)), parse_failed=True, n_tokens=7, latency_s=0.01) for _ in demos]

    planner = ModelPlanner(predict_fn, name="fake")
    report = run_closed_loop(planner, n_episodes=1, seed=2, duration_s=1.0, work_dir=tmp_path)
    assert report.counts["n_parse_failures"] == report.counts["n_plans"] == len(seen) == 2
    assert report.summary["n_tokens"] == 7.0 and not report.counts["n_crashed"]
    demo = seen[1]
    assert demo.domain == "driving" and "Historical Trajectory (last 2 seconds)" in demo.context.text
    assert "Mission Goal" not in demo.context.text
    assert len(demo.context.images) == 1 and (tmp_path / "frames").is_dir()
    from PIL import Image

    img = np.asarray(Image.open(demo.context.images[0]))
    assert img.shape == (64, 128, 3) and img.std() > 5  # not a black frame


def test_registry_and_strips(tmp_path):
    assert PLANNERS.names() == ["expert", "constant-velocity", "model"]
    with pytest.raises(KeyError, match="valid: expert"):
        get_planner("nope")
    run_closed_loop(get_planner("constant-velocity"), n_episodes=1, seed=0, duration_s=2.5, work_dir=tmp_path,
                    strip_episodes=1)
    strips = list((tmp_path / "strips").glob("*.png"))
    assert len(strips) == 1
    with pytest.raises(ValueError, match="shape"):
        PlanOutput(np.zeros((5, 2)))
