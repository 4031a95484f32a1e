"""Demonstration parts from an :class:`~rbencore_nav.datasets.highway.recorder.EpisodeRecord` (all but Experience).

The context builder :func:`build_context` is shared with the closed-loop :class:`ModelPlanner`, so a model sees
the same text layout in training and in the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.core.records import DRIVING_DT, DRIVING_HORIZON, Context
from rbencore_nav.datasets.highway import texts
from rbencore_nav.datasets.highway.frames import heading_to_ego, world_to_ego
from rbencore_nav.datasets.highway.recorder import (
    EGO_COL,
    EpisodeRecord,
    ego_future,
    ego_history,
    frame_at,
    future_boxes,
)

HEADWAY_S = 1.0
"""Forward inflation of the ego box for Collidable Objects (1 s of headway)."""


@dataclass(frozen=True)
class DemoPart:
    """One demonstration before experience retrieval.

    Attributes:
        record: ``Demonstration.to_dict()`` without the Experience primitive.
        features: ``(10,)`` retrieval key: speed [m/s], accel [m/s^2], flattened ``(4, 2)`` history [m].
        future: ``(6, 2)`` ego-frame future [m].
        boxes: ``(6, M, 5)`` other vehicles' future boxes in the ego frame (see ``recorder.future_boxes``).
    """

    record: dict[str, Any]
    features: np.ndarray
    future: np.ndarray
    boxes: np.ndarray


def yaw_rate(speed: float, steering: float, length: float) -> float:
    """highway-env kinematic-bicycle heading rate [rad/s] for a steering angle [rad]."""
    beta = np.arctan(0.5 * np.tan(steering))
    return float(speed * np.sin(beta) / (length / 2))


def ego_state(speed: float, heading: float, road_heading: float, accel: float, steering: float,
              length: float) -> texts.EgoState:
    """The road-aligned :class:`~rbencore_nav.datasets.highway.texts.EgoState` of a vehicle."""
    return texts.EgoState(speed=float(speed), yaw=float(heading_to_ego(heading, road_heading)),
                          yaw_rate=yaw_rate(speed, steering, length), accel=float(accel), steering=float(steering))


def build_context(state: texts.EgoState, history: np.ndarray, image: str | None,
                  scene: texts.SceneView | None = None) -> Context:
    """The model input: ego state + 2 s history text (no mission goal), the perception block when ``scene`` is
    given, and the frame path."""
    return Context(images=(image,) if image else (), text=texts.context_text(state, history, scene))


def _state_at(rec: EpisodeRecord, t: int) -> texts.EgoState:
    e = rec.ego[t]
    return ego_state(e[EGO_COL["speed"]], e[EGO_COL["heading"]], e[EGO_COL["road_heading"]], e[EGO_COL["accel"]], e[EGO_COL["steering"]],
                     rec.ego_length)


def others_now(rec: EpisodeRecord, t: int) -> np.ndarray:
    """``(M, 4)`` other cars now: ego-frame ``x, y``, speed, lane."""
    origin, rh = frame_at(rec, t)
    o = rec.others[t]
    return np.column_stack([world_to_ego(o[:, :2], origin, rh), o[:, 5], o[:, 6]])


def scene_view(env: Any, road_heading: float) -> texts.SceneView:
    """The :class:`~rbencore_nav.datasets.highway.texts.SceneView` of a live highway-env environment (closed loop), built as the
    recorder builds it for the demonstrations."""
    from rbencore_nav.datasets.highway.recorder import others_array

    ego = env.vehicle
    o = others_array(env)
    cars = np.column_stack([world_to_ego(o[:, :2], np.asarray(ego.position, dtype=np.float64), road_heading),
                            o[:, 5], o[:, 6]])
    return texts.SceneView(int(ego.lane_index[2]), int(env.config["lanes_count"]), cars)


def leader(rec: EpisodeRecord, t: int) -> tuple[float, float, float, float] | None:
    """``(x, y, speed, bumper gap)`` of the nearest car ahead in the ego lane, or None."""
    cars = others_now(rec, t)
    lane = rec.ego[t, EGO_COL["lane"]]
    ahead = np.flatnonzero((cars[:, 3] == lane) & (cars[:, 1] > 0))
    if ahead.size == 0:
        return None
    i = ahead[np.argmin(cars[ahead, 1])]
    gap = cars[i, 1] - rec.ego_length / 2 - rec.others[t, i, 3] / 2
    return float(cars[i, 0]), float(cars[i, 1]), float(cars[i, 2]), float(gap)


def collidable_hits(rec: EpisodeRecord, t: int, headway: float = HEADWAY_S) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Cars whose future box overlaps the constant-speed ego box inflated forward by ``headway`` seconds."""
    from highway_env.utils import rotated_rectangles_intersect

    v = float(rec.ego[t, EGO_COL["speed"]])
    boxes = future_boxes(rec, t)
    now = others_now(rec, t)[:, :2]
    hits = []
    for m in range(boxes.shape[1]):
        for k in range(DRIVING_HORIZON):
            x, y, yaw, length, width = boxes[k, m]
            tau = DRIVING_DT * (k + 1)
            ego_c = v * tau + 0.5 * v * headway
            if abs(x) > 4.0 or abs(y - ego_c) > 30.0:
                continue
            ego_rect = ((ego_c, 0.0), rec.ego_length + v * headway, rec.ego_width, 0.0)
            if rotated_rectangles_intersect(ego_rect, ((y, x), length, width, yaw)):
                hits.append((now[m], boxes[k, m, :2], tau))
                break
    return sorted(hits, key=lambda h: h[2])


def demo_part(rec: EpisodeRecord, t: int, *, seed: int, split: str, weather: str) -> DemoPart:
    """The demonstration of step ``t`` (without Experience)."""
    future, history, state = ego_future(rec, t), ego_history(rec, t), _state_at(rec, t)
    goal = texts.mission_goal(future)
    speed_lbl = texts.speed_label(state.speed, float(rec.ego[t + DRIVING_HORIZON, EGO_COL["speed"]]))
    scene = texts.SceneView(int(rec.ego[t, EGO_COL["lane"]]), rec.n_lanes, others_now(rec, t))
    prims = {
        "Mission Goal": goal,
        "Perception": texts.perception_text(scene),
        "Notable Objects": texts.notable_text(leader(rec, t), state.speed),
        "Collidable Objects": texts.collidable_text(collidable_hits(rec, t)),
        "Driving Plan": texts.driving_plan(goal, speed_lbl),
        "Weather": weather,
    }
    image = f"images/ep{rec.episode:05d}_t{t:03d}.png"
    ctx = build_context(state, history, image, scene)
    meta = {"source": "highway-env", "seed": int(seed), "episode": rec.episode, "step": t, "split": split,
            "speed_label": speed_lbl, "ego_state": state.to_dict()}
    record = {"id": f"hw{seed}-e{rec.episode:05d}-t{t:03d}", "domain": "driving", "context": ctx.to_dict(),
              "action": future.tolist(), "primitives": prims, "meta": meta}
    features = np.concatenate([[state.speed, state.accel], history.ravel()])
    return DemoPart(record, features, future, future_boxes(rec, t))
