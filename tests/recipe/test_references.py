"""Reference planners: constant velocity and the ridge regression on the context's numbers."""

import numpy as np
import pytest

from rbencore_nav.core.records import Context, Demonstration
from rbencore_nav.datasets.highway.frames import constant_velocity_plan
from rbencore_nav.recipe.references import ContextFeaturizer, RidgePlanner, constant_velocity_predictions


def _demo(i: int, vy: float, gap: float | None) -> Demonstration:
    lines = [f" - Velocity (vx,vy): (0.00,{vy:.2f})"]
    if gap is not None:
        lines.append(f" - same lane ahead: (0,{gap:.0f}), 20 m/s")
    # the future departs from constant velocity by -0.1 * gap m of forward distance at every waypoint (a car
    # ahead makes the expert brake), a relation that is linear in the context's numbers
    ref = np.array([[0.0, vy * k] for k in range(1, 7)])
    dep = -0.1 * (gap if gap is not None else 0.0) * np.arange(1, 7) / 6
    action = ref + np.stack([np.zeros(6), dep], axis=1)
    return Demonstration(f"d{i}", "driving", Context(text="\n".join(lines)), action)


def test_featurizer_templates_and_padding():
    f = ContextFeaturizer.fit(["a (1,2)\nb 3", "a (4,5)"])
    assert f.widths == (("a (#,#)", 2), ("b #", 1)) and f.dim == 5
    x = f.transform(["b 7\nc 9", "a (1,2)"])
    np.testing.assert_array_equal(x, [[0, 0, 0, 1, 7], [1, 1, 2, 0, 0]])


def test_ridge_recovers_a_linear_relation():
    train = [_demo(i, 10 + (i % 7), None if i % 3 == 0 else 5.0 + 3 * (i % 11)) for i in range(60)]
    test = [_demo(100, 12.0, 20.0), _demo(101, 14.0, None)]
    ridge = RidgePlanner.fit(train, lam=1e-8)
    pred = ridge.predict(test)
    for d in test:
        np.testing.assert_allclose(pred[d.id], d.action, atol=1e-3)


def test_ridge_refuses_no_training_data():
    with pytest.raises(ValueError, match="no training demonstrations"):
        RidgePlanner.fit([])


def test_constant_velocity_is_one_rule_for_the_tables_and_the_closed_loop():
    """10 m/s along the road, and 10 m/s heading 0.6435 rad to the right (sin 0.6, cos 0.8): waypoints every 0.5 s."""
    yaw = float(np.arcsin(0.6))
    np.testing.assert_allclose(constant_velocity_plan(10.0), [[0.0, 5.0 * k] for k in range(1, 7)])
    np.testing.assert_allclose(constant_velocity_plan(10.0, yaw), [[3.0 * k, 4.0 * k] for k in range(1, 7)])
    demos = [Demonstration("a", "driving", Context(text=""), np.zeros((6, 2)), meta={"ego_state": {"speed": 10.0,
                                                                                               "yaw": yaw}}),
             Demonstration("b", "driving", Context(text=" - Velocity (vx,vy): (0.50,4.00)"), np.zeros((6, 2)))]
    pred = constant_velocity_predictions(demos)
    np.testing.assert_allclose(pred["a"], [[3.0 * k, 4.0 * k] for k in range(1, 7)], atol=1e-12)
    assert pred["a"] == constant_velocity_plan(10.0, yaw).round(4).tolist()  # the same function, rounded to 0.1 mm
    np.testing.assert_allclose(pred["b"], [[0.5 * k, 4.0 * k] for k in range(1, 7)])  # no ego state: the context
