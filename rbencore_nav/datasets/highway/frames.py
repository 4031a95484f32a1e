"""Frame conversions between highway-env world coordinates and the planning ego frame.

Frames:
    * **world** (highway-env): metres, x along the road's start direction, y pointing to the *right* of the road
      (lane ids grow with y; ``LANE_RIGHT`` is +y). Headings are angles from +x towards +y (so a positive heading
      turns right on screen).
    * **ego** (planning, GPT-Driver/Agent-Driver convention): metres, origin at the ego's current position,
      y forward along the road direction at the ego, x to the right. The axes follow the *road*, not the ego's
      heading, so a lane change to the right shows up as positive x.

All functions are pure: they never modify their inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rbencore_nav.core.records import DRIVING_DT, DRIVING_HORIZON

# The planning waypoints (DRIVING_HORIZON future points, 0.5 ... 3.0 s) and the history points are DRIVING_DT apart.
N_HISTORY = 4
"""History points (-2.0, -1.5, -1.0, -0.5 s)."""


def world_to_ego(points: np.ndarray, origin: np.ndarray, road_heading: float) -> np.ndarray:
    """Express world points in the road-aligned ego frame.

    Args:
        points: ``(..., 2)`` world positions [m].
        origin: ``(2,)`` ego world position [m] (the ego-frame origin).
        road_heading: Road direction at the ego [rad], world convention.

    Returns:
        ``(..., 2)`` float64 ego-frame positions ``(x right, y forward)`` [m].
    """
    p = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    c, s = np.cos(road_heading), np.sin(road_heading)
    forward = p[..., 0] * c + p[..., 1] * s
    right = -p[..., 0] * s + p[..., 1] * c
    return np.stack([right, forward], axis=-1)


def ego_to_world(points: np.ndarray, origin: np.ndarray, road_heading: float) -> np.ndarray:
    """Inverse of :func:`world_to_ego`: ``(..., 2)`` ego-frame points to world positions [m]."""
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(road_heading), np.sin(road_heading)
    right, forward = p[..., 0], p[..., 1]
    wx = forward * c - right * s
    wy = forward * s + right * c
    return np.stack([wx, wy], axis=-1) + np.asarray(origin, dtype=np.float64)


def heading_to_ego(heading: np.ndarray | float, road_heading: float) -> np.ndarray:
    """World headings to ego-frame yaw: angle from the ego-frame +y (forward) axis, positive towards +x (right).

    Args:
        heading: World heading(s) [rad].
        road_heading: Road direction at the ego [rad].

    Returns:
        Yaw relative to the road, wrapped to ``(-pi, pi]`` [rad].
    """
    rel = np.asarray(heading, dtype=np.float64) - road_heading
    return np.arctan2(np.sin(rel), np.cos(rel))


def history_points(past_positions: Sequence[np.ndarray], past_velocities: Sequence[np.ndarray],
                   now_position: np.ndarray, now_velocity: np.ndarray, road_heading: float,
                   n: int = N_HISTORY, dt: float = DRIVING_DT) -> np.ndarray:
    """The ``n`` past ego positions at ``-n*dt ... -dt`` in the current ego frame.

    ``past_positions[-1]`` must be the position one planning step (``dt``) ago, not "now". When fewer than ``n``
    past positions exist (start of an episode) the missing earlier ones are filled by constant-velocity
    back-extrapolation from the earliest known state (``now`` when there is none).

    Args:
        past_positions: World positions at ``-k*dt`` for ``k = len(past), ..., 1`` (oldest first) [m].
        past_velocities: World velocities (m/s) matching ``past_positions``.
        now_position: ``(2,)`` current world position [m].
        now_velocity: ``(2,)`` current world velocity [m/s].
        road_heading: Road direction at the ego now [rad].
        n: Number of history points.
        dt: Spacing [s].

    Returns:
        ``(n, 2)`` ego-frame positions, oldest first; the last row is the position at ``-dt``.
    """
    if len(past_positions) != len(past_velocities):
        raise ValueError(f"history: {len(past_positions)} positions but {len(past_velocities)} velocities")
    pos = [np.asarray(p, dtype=np.float64) for p in list(past_positions)[-n:]]
    vel = [np.asarray(v, dtype=np.float64) for v in list(past_velocities)[-n:]]
    anchor_p = pos[0] if pos else np.asarray(now_position, dtype=np.float64)
    anchor_v = vel[0] if vel else np.asarray(now_velocity, dtype=np.float64)
    missing = n - len(pos)
    filled = [anchor_p - anchor_v * dt * k for k in range(missing, 0, -1)]
    world = np.array(filled + pos, dtype=np.float64).reshape(n, 2)
    return world_to_ego(world, now_position, road_heading)


def constant_velocity_plan(speed: float, yaw: float = 0.0, n: int = DRIVING_HORIZON, dt: float = DRIVING_DT
                           ) -> np.ndarray:
    """Constant-velocity future waypoints in the ego frame.

    Args:
        speed: Current speed [m/s].
        yaw: Heading relative to the road [rad], positive to the right.
        n: Waypoints.
        dt: Spacing [s].

    Returns:
        ``(n, 2)`` ego-frame waypoints at ``dt, 2 dt, ...`` [m].
    """
    t = dt * np.arange(1, n + 1, dtype=np.float64)
    return np.stack([speed * np.sin(yaw) * t, speed * np.cos(yaw) * t], axis=-1)
