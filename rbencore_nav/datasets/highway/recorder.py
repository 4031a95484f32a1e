"""Record one expert (IDM/MOBIL) episode in highway-env at 2 Hz and turn it into demonstration parts.

One episode is a pure function of ``(seed, episode index, steps, env id, config, diversity)``: the environment
is reset with :func:`~rbencore_nav.datasets.highway.env.seed_for` and every random choice of ours comes from a per-episode
``numpy`` generator, so the output does not depend on which process records it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.records import DRIVING_HORIZON
from rbencore_nav.datasets.highway import env as henv
from rbencore_nav.datasets.highway.frames import N_HISTORY, heading_to_ego, history_points, world_to_ego

_ENV_CACHE: dict[str, Any] = {}


@dataclass(frozen=True)
class EpisodeRecord:
    """The 2 Hz state log of one episode (``T`` snapshots, ``M`` other vehicles; world frame).

    Attributes:
        episode: Episode index.
        ego: ``(T, 11)`` columns ``EGO_COLUMNS``.
        others: ``(T, M, 7)`` columns ``x, y, heading, length, width, speed, lane``.
        n_lanes: Lanes of the road.
        ego_length: Ego length [m].
        ego_width: Ego width [m].
        n_lane_change_cmds: Random lane changes commanded.
    """

    episode: int
    ego: np.ndarray
    others: np.ndarray
    n_lanes: int
    ego_length: float
    ego_width: float
    n_lane_change_cmds: int


EGO_COLUMNS = ("x", "y", "vx", "vy", "heading", "speed", "accel", "steering", "lane", "lat", "road_heading",
               "crashed", "lane_width")
EGO_COL = {name: i for i, name in enumerate(EGO_COLUMNS)}


def ego_arrays(vehicle: Any, road_heading: float) -> list[float]:
    """The ``EGO_COLUMNS`` values of a highway-env vehicle."""
    lane = vehicle.road.network.get_lane(vehicle.lane_index)
    s, lat = lane.local_coordinates(vehicle.position)
    return [float(vehicle.position[0]), float(vehicle.position[1]), float(vehicle.velocity[0]),
            float(vehicle.velocity[1]), float(vehicle.heading), float(vehicle.speed),
            float(vehicle.action.get("acceleration", 0.0)), float(vehicle.action.get("steering", 0.0)),
            float(vehicle.lane_index[2]), float(lat), road_heading, float(vehicle.crashed), float(lane.width_at(s))]


def others_array(env: Any) -> np.ndarray:
    """``(M, 7)`` state of every non-ego vehicle, in road order."""
    rows = [[v.position[0], v.position[1], v.heading, v.LENGTH, v.WIDTH, v.speed, v.lane_index[2]]
            for v in env.road.vehicles if v is not env.vehicle]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def _get_env(env_id: str, config: Mapping[str, Any]) -> Any:
    key = json.dumps([env_id, config], sort_keys=True, default=str)
    if key not in _ENV_CACHE:
        _ENV_CACHE.clear()
        _ENV_CACHE[key] = henv.make_env(env_id, config, render=True)
    return _ENV_CACHE[key]


def record_episode(episode: int, *, seed: int, steps: int, env_id: str, config: Mapping[str, Any],
                   diversity: henv.DiversityConfig, image_dir: Path | None) -> EpisodeRecord:
    """Drive ``steps + DRIVING_HORIZON`` 2 Hz steps with the expert; save a frame (PNG) for each of the first ``steps``.

    The episode stops early when the ego crashes. Frames are ``images/ep{episode:05d}_t{t:03d}.png``.
    """
    from PIL import Image

    env = _get_env(env_id, config)
    rng = np.random.default_rng([int(seed), int(episode), 1])
    env.reset(seed=henv.seed_for(seed, episode))
    henv.randomize_other_speeds(env, rng, diversity.other_speed)
    ego = henv.install_expert(env, float(rng.uniform(*diversity.ego_speed)), diversity.time_wanted)
    next_resample = float(rng.uniform(*diversity.resample_s))
    ego_log, others_log, n_cmds = [], [], 0
    for t in range(steps + DRIVING_HORIZON + 1):
        ego_log.append(ego_arrays(ego, henv.road_heading(ego)))
        others_log.append(others_array(env))
        if image_dir is not None and t < steps:
            Image.fromarray(env.render()).save(image_dir / f"ep{episode:05d}_t{t:03d}.png", optimize=False)
        if ego.crashed or t == steps + DRIVING_HORIZON:
            break
        if env.time >= next_resample:
            ego.target_speed = float(rng.uniform(*diversity.ego_speed))
            next_resample += float(rng.uniform(*diversity.resample_s))
        if rng.random() < diversity.lane_change_p:
            n_cmds += int(henv.try_lane_change(ego, rng))
        env.step(None)
    return EpisodeRecord(episode, np.asarray(ego_log), np.stack(others_log), int(env.config["lanes_count"]),
                         float(ego.LENGTH), float(ego.WIDTH), n_cmds)


def valid_steps(rec: EpisodeRecord, steps: int) -> list[int]:
    """Steps ``t < steps`` whose full 3 s future was recorded without an ego crash."""
    crashed = rec.ego[:, EGO_COL["crashed"]] > 0
    last = len(rec.ego) - 1
    h = DRIVING_HORIZON
    return [t for t in range(min(steps, len(rec.ego))) if t + h <= last and not crashed[t:t + h + 1].any()]


def frame_at(rec: EpisodeRecord, t: int) -> tuple[np.ndarray, float]:
    """Ego world position and road heading at step ``t`` (the ego frame of that step)."""
    return rec.ego[t, [EGO_COL["x"], EGO_COL["y"]]], float(rec.ego[t, EGO_COL["road_heading"]])


def ego_future(rec: EpisodeRecord, t: int) -> np.ndarray:
    """``(6, 2)`` ego-frame future positions at 0.5 ... 3.0 s after step ``t``."""
    origin, rh = frame_at(rec, t)
    return world_to_ego(rec.ego[t + 1:t + DRIVING_HORIZON + 1, [EGO_COL["x"], EGO_COL["y"]]], origin, rh)


def ego_history(rec: EpisodeRecord, t: int) -> np.ndarray:
    """``(4, 2)`` ego-frame history at -2.0 ... -0.5 s (constant-velocity back-extrapolated before t = 0)."""
    origin, rh = frame_at(rec, t)
    lo = max(0, t - N_HISTORY)
    past_p = list(rec.ego[lo:t, [EGO_COL["x"], EGO_COL["y"]]])
    past_v = list(rec.ego[lo:t, [EGO_COL["vx"], EGO_COL["vy"]]])
    return history_points(past_p, past_v, origin, rec.ego[t, [EGO_COL["vx"], EGO_COL["vy"]]], rh)


def future_boxes(rec: EpisodeRecord, t: int) -> np.ndarray:
    """``(6, M, 5)`` other vehicles' future boxes ``(x, y, yaw, length, width)`` in the ego frame of step ``t``."""
    origin, rh = frame_at(rec, t)
    fut = rec.others[t + 1:t + DRIVING_HORIZON + 1]
    xy = world_to_ego(fut[..., :2], origin, rh)
    yaw = heading_to_ego(fut[..., 2], rh)
    return np.concatenate([xy, yaw[..., None], fut[..., 3:5]], axis=-1)


def timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    """``(fn(*args, **kwargs), seconds)``."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0
