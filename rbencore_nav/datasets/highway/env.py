"""highway-env set-up shared by the demonstration recorder and the closed-loop harness.

Never set ``SDL_VIDEODRIVER=dummy`` (highway-env then returns all-black frames); rendering uses
``offscreen_rendering=True`` and ``render_mode="rgb_array"``. highway-env and gymnasium are imported inside
the functions so importing this module stays cheap.
"""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

DEFAULT_ENV_ID = "highway-fast-v0"

DATA_CONFIG: dict[str, Any] = {
    "lanes_count": 3, "vehicles_count": 20, "vehicles_density": 2.0,
    "policy_frequency": 2, "simulation_frequency": 10, "duration": 1000,
    "screen_width": 128, "screen_height": 64, "scaling": 2.0, "offscreen_rendering": True,
    "observation": {"type": "AttributesObservation", "attributes": ["time"]},
}
"""Recorder config: 2 Hz decisions, 10 Hz physics (a multiple of the policy frequency; at 4 Hz the lane-keeping
controller oscillates). The observation is a cheap placeholder: we read the simulator state directly."""

CLOSED_LOOP_CONFIG: dict[str, Any] = {
    **DATA_CONFIG, "policy_frequency": 10, "simulation_frequency": 10, "offroad_terminal": True,
    "action": {"type": "ContinuousAction"},
}
"""Closed-loop config: ContinuousAction at 10 Hz (acceleration +-5 m/s^2, steering +-pi/4)."""


@dataclass(frozen=True)
class DiversityConfig:
    """Randomisation that keeps the expert labels from collapsing to KEEP LANE / CONSTANT SPEED.

    Attributes:
        other_speed: ``(low, high)`` uniform target speeds of the other cars [m/s].
        ego_speed: ``(low, high)`` uniform ego target speed [m/s].
        resample_s: ``(low, high)`` uniform interval between ego target-speed resamples [s].
        lane_change_p: Probability per 0.5 s step of commanding a random safe adjacent-lane change.
        time_wanted: IDM desired time gap of the ego [s] (set on the instance; it is a class attribute).
    """

    other_speed: tuple[float, float] = (16.0, 28.0)
    ego_speed: tuple[float, float] = (18.0, 32.0)
    resample_s: tuple[float, float] = (6.0, 12.0)
    lane_change_p: float = 0.12
    time_wanted: float = 1.5

    def to_dict(self) -> dict[str, Any]:
        """The record as a JSON-ready dict (the inverse of :meth:`from_dict`)."""
        return {"other_speed": list(self.other_speed), "ego_speed": list(self.ego_speed),
                "resample_s": list(self.resample_s), "lane_change_p": self.lane_change_p,
                "time_wanted": self.time_wanted}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DiversityConfig:
        """The record read back from :meth:`to_dict`'s dict."""
        return cls(other_speed=tuple(d.get("other_speed", cls.other_speed)),
                   ego_speed=tuple(d.get("ego_speed", cls.ego_speed)),
                   resample_s=tuple(d.get("resample_s", cls.resample_s)),
                   lane_change_p=float(d.get("lane_change_p", cls.lane_change_p)),
                   time_wanted=float(d.get("time_wanted", cls.time_wanted)))


def resolve_config(base: Mapping[str, Any], override: Mapping[str, Any] | None) -> dict[str, Any]:
    """``base`` updated by ``override`` (a new dict), checked for the frequency pitfall."""
    cfg = copy.deepcopy(dict(base))
    cfg.update(copy.deepcopy(dict(override or {})))
    sim, pol = int(cfg["simulation_frequency"]), int(cfg["policy_frequency"])
    if sim % pol != 0:
        raise ValueError(f"env config: simulation_frequency ({sim}) must be a multiple of policy_frequency ({pol})")
    if os.environ.get("SDL_VIDEODRIVER") == "dummy":
        raise RuntimeError("SDL_VIDEODRIVER=dummy makes highway-env render black frames; unset it")
    return cfg


def _usable_runtime_dir(path: str | None) -> bool:
    """True for a folder owned by this user with mode 0700 (what SDL requires of ``XDG_RUNTIME_DIR``)."""
    if not path:
        return False
    try:
        st = os.stat(path)
    except OSError:
        return False
    return os.path.isdir(path) and st.st_uid == os.getuid() and (st.st_mode & 0o777) == 0o700


def quiet_sdl() -> None:
    """Keep pygame / SDL quiet before highway-env imports them: no audio device, no support prompt, and a private
    ``XDG_RUNTIME_DIR`` (mode 0700) when the inherited one is missing or unusable (SDL otherwise prints
    ``error: XDG_RUNTIME_DIR is invalid`` per window). The video driver is left alone (module docstring)."""
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    if not _usable_runtime_dir(os.environ.get("XDG_RUNTIME_DIR")):
        import atexit
        import shutil
        import tempfile

        private = tempfile.mkdtemp(prefix="rbencore-xdg-")  # mkdtemp makes it 0700
        atexit.register(shutil.rmtree, private, True)
        os.environ["XDG_RUNTIME_DIR"] = private


def make_env(env_id: str, config: Mapping[str, Any], render: bool = True) -> Any:
    """A highway-env environment (unwrapped) with ``config`` applied."""
    quiet_sdl()
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env = gym.make(env_id, config=dict(config), render_mode="rgb_array" if render else None)
    return env.unwrapped


def seed_for(seed: int, episode: int) -> int:
    """The 31-bit environment seed of episode ``episode`` of a run seeded with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0] & 0x7FFFFFFF)


def road_heading(vehicle: Any) -> float:
    """Direction of the vehicle's current lane at its position [rad] (world convention)."""
    lane = vehicle.road.network.get_lane(vehicle.lane_index)
    s, _ = lane.local_coordinates(vehicle.position)
    return float(lane.heading_at(s))


def install_expert(env: Any, target_speed: float, time_wanted: float) -> Any:
    """Replace the ego by an IDM/MOBIL vehicle built from it; ``env.step(None)`` then lets the road drive it."""
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.graphics import VehicleGraphics

    old = env.vehicle
    ego = IDMVehicle(old.road, old.position, heading=old.heading, speed=old.speed,
                     target_lane_index=old.lane_index, target_speed=target_speed)
    ego.TIME_WANTED = time_wanted
    ego.color = VehicleGraphics.EGO_COLOR
    road = env.road
    road.vehicles[road.vehicles.index(old)] = ego
    env.vehicle = ego
    return ego


def randomize_other_speeds(env: Any, rng: np.random.Generator, low_high: tuple[float, float]) -> None:
    """Give every non-ego vehicle a uniform random target speed (vehicles in road order)."""
    for v in env.road.vehicles:
        if v is not env.vehicle and hasattr(v, "target_speed"):
            v.target_speed = float(rng.uniform(*low_high))


def try_lane_change(ego: Any, rng: np.random.Generator, max_braking: float = 2.0) -> bool:
    """Command a random adjacent-lane change when it is safe (MOBIL's safety criterion); returns success."""
    if ego.lane_index != ego.target_lane_index or ego.crashed:
        return False
    sides = list(ego.road.network.side_lanes(ego.lane_index))
    if not sides:
        return False
    lane_index = sides[int(rng.integers(len(sides)))]
    if not ego.road.network.get_lane(lane_index).is_reachable_from(ego.position):
        return False
    front, rear = ego.road.neighbour_vehicles(ego, lane_index)
    if rear is not None and ego.acceleration(ego_vehicle=rear, front_vehicle=ego) < -max_braking:
        return False
    if ego.acceleration(ego_vehicle=ego, front_vehicle=front) < -max_braking:
        return False
    ego.target_lane_index = lane_index
    return True
