"""Trajectory tracking for highway-env's ContinuousAction: pure pursuit + proportional speed control.

highway-env's kinematic bicycle is referenced at the centre (length L): slip ``beta = atan(tan(delta) / 2)``
and heading rate ``v sin(beta) / (L / 2)``, so the centre follows a curvature ``2 sin(beta) / L``. Pure pursuit
asks for the curvature ``2 sin(alpha) / Ld`` of the arc through the look-ahead point, hence
``sin(beta) = L sin(alpha) / Ld``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbencore_nav.core.records import DRIVING_DT

ACCEL_MAX = 5.0
"""ContinuousAction acceleration range [m/s^2]."""
STEER_MAX = np.pi / 4
"""ContinuousAction steering range [rad]."""


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker gains.

    Attributes:
        min_lookahead: Minimum look-ahead distance [m].
        lookahead_gain: Look-ahead time [s] (Ld = max(min_lookahead, gain * v)).
        speed_gain: Proportional speed gain [1/s].
        speed_preview: Preview time on the planned speed profile [s].
    """

    min_lookahead: float = 6.0
    lookahead_gain: float = 0.6
    speed_gain: float = 2.0
    speed_preview: float = 0.25

    def to_dict(self) -> dict[str, float]:
        return {"min_lookahead": self.min_lookahead, "lookahead_gain": self.lookahead_gain,
                "speed_gain": self.speed_gain, "speed_preview": self.speed_preview}


def lookahead_point(path: np.ndarray, position: np.ndarray, distance: float) -> np.ndarray:
    """The first point of ``path`` (beyond the closest point) at least ``distance`` from ``position``.

    Args:
        path: ``(n, 2)`` world polyline [m], n >= 2; it is extended along its last segment when too short.
        position: ``(2,)`` current position [m].
        distance: Look-ahead distance [m].

    Returns:
        ``(2,)`` world point on the (extended) polyline.
    """
    p = np.asarray(path, dtype=np.float64)
    last = p[-1] - p[-2]
    norm = np.linalg.norm(last)
    ext = p[-1] + (last / norm if norm > 1e-9 else np.zeros(2)) * (distance + 1.0)
    p = np.vstack([p, ext])
    seg = np.diff(p, axis=0)
    lengths = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    n_sub = np.maximum(1, np.ceil(lengths / 0.25)).astype(int)
    dense = np.vstack([p[i] + np.outer(np.arange(n_sub[i]) / n_sub[i], seg[i]) for i in range(len(seg))] + [p[-1:]])
    d = np.linalg.norm(dense - np.asarray(position, dtype=np.float64), axis=1)
    start = int(np.argmin(d))
    beyond = np.flatnonzero(d[start:] >= distance)
    return dense[start + beyond[0]] if beyond.size else dense[-1]


def pure_pursuit_steering(position: np.ndarray, heading: float, speed: float, target: np.ndarray, length: float,
                          lookahead: float) -> float:
    """Steering angle [rad] towards ``target`` for highway-env's centre-referenced bicycle (clipped)."""
    rel = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    alpha = np.arctan2(rel[1], rel[0]) - heading
    alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
    sin_beta = np.clip(length * np.sin(alpha) / max(lookahead, 1e-6), -0.99, 0.99)
    delta = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
    return float(np.clip(delta, -STEER_MAX, STEER_MAX))


def planned_speed(world_plan: np.ndarray, speed0: float, elapsed: float) -> float:
    """Speed [m/s] of a plan ``elapsed`` seconds after it was made.

    Args:
        world_plan: ``(7, 2)`` planning origin followed by the 6 waypoints (world) [m].
        speed0: Speed at planning time [m/s].
        elapsed: Time since planning [s].
    """
    seg = np.linalg.norm(np.diff(np.asarray(world_plan, dtype=np.float64), axis=0), axis=1) / DRIVING_DT
    times = np.concatenate([[0.0], DRIVING_DT * (np.arange(len(seg)) + 0.5)])
    return float(np.interp(elapsed, times, np.concatenate([[speed0], seg])))


def track_action(world_plan: np.ndarray, speed0: float, elapsed: float, position: np.ndarray, heading: float,
                 speed: float, length: float, cfg: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """ContinuousAction ``[acceleration, steering]`` in ``[-1, 1]^2`` to follow ``world_plan``."""
    ld = max(cfg.min_lookahead, cfg.lookahead_gain * speed)
    target = lookahead_point(world_plan, position, ld)
    delta = pure_pursuit_steering(position, heading, speed, target, length, ld)
    v_ref = planned_speed(world_plan, speed0, elapsed + cfg.speed_preview)
    accel = float(np.clip(cfg.speed_gain * (v_ref - speed), -ACCEL_MAX, ACCEL_MAX))
    return np.array([accel / ACCEL_MAX, delta / STEER_MAX], dtype=np.float64)
