"""Planners for the highway-env closed loop: one small interface, registered by name.

A planner maps a batch of :class:`PlannerObservation` to :class:`PlanOutput` (6 ego-frame waypoints at
0.5 ... 3.0 s, x right / y forward, metres). The harness calls :meth:`Planner.plan_batch` once per replanning
tick with every live episode, so model planners can batch their decoding.
"""

from __future__ import annotations

import copy
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rbencore_nav.core.records import DRIVING_DT, DRIVING_HORIZON, Demonstration
from rbencore_nav.core.registry import Registry
from rbencore_nav.datasets.highway.demo_builder import build_context
from rbencore_nav.datasets.highway.frames import constant_velocity_plan, world_to_ego
from rbencore_nav.datasets.highway.texts import EgoState, SceneView


@dataclass(frozen=True)
class PlannerObservation:
    """What a planner sees at one replanning tick.

    Attributes:
        episode: Episode index.
        tick: Replanning tick (0 at t = 0; one every 0.5 s).
        state: Current road-aligned ego state.
        history: ``(4, 2)`` ego-frame positions at -2.0 ... -0.5 s [m]; the last row is the position one tick
            ago (never "now"); before t = 0 constant-velocity back-extrapolated.
        image: Path of the current top-down frame (None unless the planner needs images).
        position: ``(2,)`` ego world position [m] (origin of the ego frame).
        road_heading: Road direction at the ego [rad] (world convention).
        sim: The live highway-env environment (read-only use; planners must not step it).
        scene: What perception reports (lanes and the other cars in the ego frame), as in the demonstrations'
            context; None leaves the perception block out.
    """

    episode: int
    tick: int
    state: EgoState
    history: np.ndarray
    image: str | None = None
    position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    road_heading: float = 0.0
    sim: Any = field(default=None, repr=False, compare=False)
    scene: SceneView | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {"episode": self.episode, "tick": self.tick, "state": self.state.to_dict(),
                "history": np.asarray(self.history).tolist(), "image": self.image,
                "position": np.asarray(self.position).tolist(), "road_heading": self.road_heading}

    def to_demonstration(self) -> Demonstration:
        """The observation as a driving :class:`Demonstration` built with the demos' context builder.

        The action is a placeholder (zeros) because the future is unknown; ``meta["closed_loop"]`` is True.
        """
        ctx = build_context(self.state, self.history, self.image, self.scene)
        return Demonstration(id=f"closed-loop-e{self.episode:05d}-k{self.tick:04d}", domain="driving", context=ctx,
                             action=np.zeros((DRIVING_HORIZON, 2)), meta={"closed_loop": True, "episode": self.episode,
                                                                  "tick": self.tick})


@dataclass(frozen=True)
class PlanOutput:
    """One planned trajectory.

    Attributes:
        traj: ``(6, 2)`` ego-frame waypoints at 0.5 ... 3.0 s [m].
        parse_failed: The model output could not be parsed (``traj`` is then not used by the harness).
        n_tokens: Generated tokens (0 for rule-based planners).
        latency_s: Planning time attributed to this output [s].
    """

    traj: np.ndarray
    parse_failed: bool = False
    n_tokens: int = 0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        traj = np.array(self.traj, dtype=np.float64)
        if traj.shape != (DRIVING_HORIZON, 2):
            raise ValueError(f"PlanOutput.traj must have shape ({DRIVING_HORIZON}, 2), got {traj.shape}")
        traj.setflags(write=False)
        object.__setattr__(self, "traj", traj)

    def to_dict(self) -> dict[str, Any]:
        return {"traj": self.traj.tolist(), "parse_failed": self.parse_failed, "n_tokens": self.n_tokens,
                "latency_s": self.latency_s}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlanOutput:
        return cls(np.asarray(d["traj"]), bool(d.get("parse_failed", False)), int(d.get("n_tokens", 0)),
                   float(d.get("latency_s", 0.0)))


class Planner(ABC):
    """Maps observations to plans. ``needs_image`` asks the harness to render and save frames."""

    name: str = "planner"
    needs_image: bool = False

    @abstractmethod
    def plan_batch(self, observations: Sequence[PlannerObservation]) -> list[PlanOutput]:
        """One :class:`PlanOutput` per observation, in order."""

    def plan(self, observation: PlannerObservation) -> PlanOutput:
        """Convenience: plan a single observation."""
        return self.plan_batch([observation])[0]

    def params(self) -> dict[str, Any]:
        """The planner's parameters (echoed in results)."""
        return {}


class ConstantVelocityPlanner(Planner):
    """Keeps the current speed and heading relative to the road."""

    name = "constant-velocity"

    def plan_batch(self, observations: Sequence[PlannerObservation]) -> list[PlanOutput]:
        return [PlanOutput(constant_velocity_plan(o.state.speed, o.state.yaw)) for o in observations]


class ExpertPlanner(Planner):
    """IDM/MOBIL rollout of the ego on a copy of the live road (the data expert, without randomisation).

    Args:
        target_speed: IDM target speed of the ego [m/s].
        time_wanted: IDM desired time gap [s].
        radius: Only vehicles within this distance of the ego are simulated [m].
    """

    name = "expert"

    def __init__(self, target_speed: float = 25.0, time_wanted: float = 1.5, radius: float = 80.0) -> None:
        self.target_speed = float(target_speed)
        self.time_wanted = float(time_wanted)
        self.radius = float(radius)

    def params(self) -> dict[str, Any]:
        return {"target_speed": self.target_speed, "time_wanted": self.time_wanted, "radius": self.radius}

    def plan_batch(self, observations: Sequence[PlannerObservation]) -> list[PlanOutput]:
        out = []
        for o in observations:
            t0 = time.perf_counter()
            traj = self._rollout(o)
            out.append(PlanOutput(traj, latency_s=time.perf_counter() - t0))
        return out

    def _rollout(self, o: PlannerObservation) -> np.ndarray:
        if o.sim is None:
            raise ValueError(f"ExpertPlanner needs the live simulator (episode {o.episode}, tick {o.tick})")
        env = o.sim
        road, ego = self._copy_road(env)
        freq = int(env.config["simulation_frequency"])
        per_step = int(round(DRIVING_DT * freq))
        pts = []
        for k in range(DRIVING_HORIZON * per_step):
            road.act()
            road.step(1.0 / freq)
            if (k + 1) % per_step == 0:
                pts.append(np.array(ego.position, dtype=np.float64))
        return world_to_ego(np.array(pts), o.position, o.road_heading)

    def _copy_road(self, env: Any) -> tuple[Any, Any]:
        """A road sharing the (static) network, with copies of the vehicles within ``radius`` of the ego."""
        from highway_env.road.road import Road
        from highway_env.vehicle.behavior import IDMVehicle

        live = env.vehicle
        road = Road(network=env.road.network, np_random=copy.deepcopy(env.road.np_random))
        ego = IDMVehicle(road, live.position, heading=live.heading, speed=live.speed,
                         target_lane_index=live.lane_index, target_speed=self.target_speed)
        ego.TIME_WANTED = self.time_wanted
        road.vehicles.append(ego)
        for v in env.road.vehicles:
            if v is live or np.linalg.norm(v.position - live.position) > self.radius:
                continue
            c = copy.copy(v)
            c.road, c.position, c.action = road, np.array(v.position, dtype=np.float64), dict(v.action)
            c.history, c.log = type(v.history)(maxlen=v.history.maxlen), []
            if getattr(v, "route", None):
                c.route = list(v.route)
            road.vehicles.append(c)
        return road, ego

class ModelPlanner(Planner):
    """Wraps ``predict_fn(demos) -> list[PlanOutput]`` (e.g. ``recipe.predict.make_predict_fn(run_dir, forced)``).

    Each observation becomes a :class:`Demonstration` through :meth:`PlannerObservation.to_demonstration`,
    i.e. the same context builder as the recorded demonstrations.
    """

    name = "model"
    needs_image = True

    def __init__(self, predict_fn: Callable[[list[Demonstration]], list[PlanOutput]], name: str = "model",
                 params: dict[str, Any] | None = None) -> None:
        self.predict_fn = predict_fn
        self.name = name
        self._params = dict(params or {})

    def params(self) -> dict[str, Any]:
        return dict(self._params)

    def plan_batch(self, observations: Sequence[PlannerObservation]) -> list[PlanOutput]:
        demos = [o.to_demonstration() for o in observations]
        outs = list(self.predict_fn(demos))
        if len(outs) != len(demos):
            raise ValueError(f"predict_fn returned {len(outs)} outputs for {len(demos)} demonstrations")
        return outs


PLANNERS: Registry[Callable[..., Planner]] = Registry("planner")
PLANNERS.register("expert", ExpertPlanner)
PLANNERS.register("constant-velocity", ConstantVelocityPlanner)
PLANNERS.register("model", ModelPlanner)


def get_planner(name: str, **kwargs: Any) -> Planner:
    """Instantiate a registered planner (``KeyError`` lists the valid names)."""
    return PLANNERS.get(name)(**kwargs)
