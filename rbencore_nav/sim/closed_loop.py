"""Closed-loop evaluation of a :class:`~rbencore_nav.sim.planners.Planner` in highway-env.

ContinuousAction at 10 Hz; the plan (6 ego-frame waypoints) is tracked by pure pursuit (look-ahead
``max(6, 0.6 v)``) and proportional speed control and replanned every 0.5 s. All live episodes are planned in
one ``plan_batch`` call per replanning tick. The history given to planners ends at the position one tick
(0.5 s) ago; before t = 0 it is constant-velocity back-extrapolated.

Example:
    >>> from rbencore_nav.sim.closed_loop import run_closed_loop
    >>> from rbencore_nav.sim.planners import ExpertPlanner
    >>> report = run_closed_loop(ExpertPlanner(), n_episodes=5, seed=0, duration_s=20.0)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import env_block
from rbencore_nav.core.records import DRIVING_DT
from rbencore_nav.datasets.highway import env as henv
from rbencore_nav.datasets.highway.demo_builder import ego_state, scene_view
from rbencore_nav.datasets.highway.frames import constant_velocity_plan, ego_to_world, history_points
from rbencore_nav.sim.planners import Planner, PlannerObservation, PlanOutput
from rbencore_nav.sim.tracking import TrackerConfig, track_action

logger = logging.getLogger(__name__)

METRICS = ("crash_rate", "offroad_rate", "survival_s", "progress_m", "mean_speed", "mean_abs_jerk",
           "parse_failure_rate", "latency_s", "n_tokens")


@dataclass(frozen=True)
class EpisodeOutcome:
    """One closed-loop episode.

    Attributes:
        episode: Index. crashed / offroad: outcome flags. survival_s: time until crash / off-road (or the
        duration). progress_m: distance travelled along the road. mean_speed: [m/s]. mean_abs_jerk: mean
        |d accel / dt| of the longitudinal speed [m/s^3]. n_plans, n_parse_failures: planner calls and
        unparseable outputs. latency_s: mean planning latency per plan. n_tokens: mean generated tokens per
        plan. n_fallback: plans replaced by a constant-velocity plan (unparseable or non-finite outputs).
    """

    episode: int
    crashed: bool
    offroad: bool
    survival_s: float
    progress_m: float
    mean_speed: float
    mean_abs_jerk: float
    n_plans: int
    n_parse_failures: int
    latency_s: float
    n_tokens: float
    n_fallback: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ClosedLoopReport:
    """Aggregated closed-loop results of one planner (``to_dict`` is the results JSON)."""

    planner: str
    params: Mapping[str, Any]
    episodes: tuple[EpisodeOutcome, ...]
    summary: Mapping[str, float]
    counts: Mapping[str, int]
    env: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"planner": self.planner, "params": dict(self.params), "counts": dict(self.counts),
                "summary": dict(self.summary), "episodes": [e.to_dict() for e in self.episodes], "env": dict(self.env)}


class _Episode:
    """Mutable state of one live episode (internal)."""

    def __init__(self, index: int, env: Any, frames_dir: Path | None) -> None:
        self.index, self.env, self.frames_dir = index, env, frames_dir
        v = env.vehicle
        self.start_s = self._s()
        self.past_p: list[np.ndarray] = []
        self.past_v: list[np.ndarray] = []
        self.speeds = [float(v.speed)]
        self.plan: np.ndarray | None = None
        self.plan_speed0 = float(v.speed)
        self.plan_time = 0.0
        self.time = 0.0
        self.done = False
        self.crashed = self.offroad = False
        self.n_plans = self.n_fail = self.n_fallback = 0
        self.latency: list[float] = []
        self.tokens: list[int] = []
        self.strip: list[np.ndarray] = []

    def _s(self) -> float:
        v = self.env.vehicle
        return float(v.road.network.get_lane(v.lane_index).local_coordinates(v.position)[0])

    def observation(self, tick: int, needs_image: bool) -> PlannerObservation:
        v = self.env.vehicle
        rh = henv.road_heading(v)
        hist = history_points(self.past_p, self.past_v, v.position, v.velocity, rh)
        image = None
        if needs_image:
            from PIL import Image

            image = str(self.frames_dir / f"ep{self.index:05d}_k{tick:04d}.png")
            Image.fromarray(self.env.render()).save(image)
        state = ego_state(v.speed, v.heading, rh, v.action.get("acceleration", 0.0), v.action.get("steering", 0.0),
                          v.LENGTH)
        return PlannerObservation(self.index, tick, state, hist, image, np.array(v.position, dtype=np.float64), rh,
                                  self.env, scene_view(self.env, rh))

    def accept(self, obs: PlannerObservation, out: PlanOutput) -> None:
        self.n_plans += 1
        self.latency.append(float(out.latency_s))
        self.tokens.append(int(out.n_tokens))
        traj = out.traj
        if out.parse_failed or not np.isfinite(traj).all():
            self.n_fail += bool(out.parse_failed)
            self.n_fallback += 1
            traj = constant_velocity_plan(obs.state.speed, obs.state.yaw)
        self.plan = np.vstack([obs.position, ego_to_world(traj, obs.position, obs.road_heading)])
        self.plan_speed0, self.plan_time = obs.state.speed, self.time
        v = self.env.vehicle
        self.past_p.append(np.array(v.position, dtype=np.float64))
        self.past_v.append(np.array(v.velocity, dtype=np.float64))

    def control_step(self, tracker: TrackerConfig, duration_s: float) -> None:
        v = self.env.vehicle
        action = track_action(self.plan, self.plan_speed0, self.time - self.plan_time, v.position, v.heading,
                              v.speed, v.LENGTH, tracker)
        _, _, terminated, _, info = self.env.step(action)
        self.time += 1.0 / self.env.config["policy_frequency"]
        self.speeds.append(float(v.speed))
        self.crashed = bool(info.get("crashed", v.crashed))
        self.offroad = self.offroad or not v.on_road
        self.done = self.crashed or self.offroad or bool(terminated) or self.time >= duration_s - 1e-9

    def outcome(self) -> EpisodeOutcome:
        dt = 1.0 / self.env.config["policy_frequency"]
        acc = np.diff(self.speeds) / dt
        jerk = np.abs(np.diff(acc)) / dt if len(acc) > 1 else np.zeros(1)
        return EpisodeOutcome(self.index, self.crashed, self.offroad, self.time, self._s() - self.start_s,
                              float(np.mean(self.speeds)), float(np.mean(jerk)), self.n_plans, self.n_fail,
                              float(np.mean(self.latency)) if self.latency else 0.0,
                              float(np.mean(self.tokens)) if self.tokens else 0.0, self.n_fallback)


def _start_episodes(n_episodes: int, seed: int, env_id: str, cfg: Mapping[str, Any], render: bool,
                    frames_dir: Path | None) -> list[_Episode]:
    eps = []
    div = henv.DiversityConfig()
    for e in range(n_episodes):
        env = henv.make_env(env_id, cfg, render=render)
        env.reset(seed=henv.seed_for(seed, e))
        henv.randomize_other_speeds(env, np.random.default_rng([int(seed), int(e), 1]), div.other_speed)
        eps.append(_Episode(e, env, frames_dir))
    return eps


def run_closed_loop(planner: Planner, *, n_episodes: int, seed: int, duration_s: float = 30.0,
                    env_id: str = henv.DEFAULT_ENV_ID, config: Mapping[str, Any] | None = None,
                    tracker: TrackerConfig | None = None, work_dir: str | Path | None = None,
                    strip_episodes: int = 0) -> ClosedLoopReport:
    """Run ``n_episodes`` closed-loop episodes of ``planner``.

    Args:
        planner: The planner.
        n_episodes: Episodes (all run in lockstep and are planned in one batch per tick).
        seed: Episode ``e`` resets with ``seed_for(seed, e)``.
        duration_s: Episode length [s].
        env_id: highway-env id.
        config: Overrides of :data:`~rbencore_nav.datasets.highway.env.CLOSED_LOOP_CONFIG`.
        tracker: Tracker gains.
        work_dir: Folder for frames given to image planners and for strips (required when used).
        strip_episodes: Save a frame strip with the plan overlaid for the first this many episodes.

    Returns:
        The :class:`ClosedLoopReport`.
    """
    cfg = henv.resolve_config(henv.CLOSED_LOOP_CONFIG, config)
    tracker = tracker or TrackerConfig()
    per_tick = int(round(DRIVING_DT * cfg["policy_frequency"]))
    if per_tick < 1 or abs(per_tick - DRIVING_DT * cfg["policy_frequency"]) > 1e-9:
        raise ValueError(f"policy_frequency {cfg['policy_frequency']} Hz is not a multiple of {1 / DRIVING_DT:g} Hz "
                         "replanning")
    render = planner.needs_image or strip_episodes > 0
    if render and work_dir is None:
        raise ValueError("work_dir is required for image planners and frame strips")
    frames_dir = Path(work_dir) / "frames" if work_dir is not None else None
    if frames_dir is not None:
        frames_dir.mkdir(parents=True, exist_ok=True)
    eps = _start_episodes(n_episodes, seed, env_id, cfg, render, frames_dir)
    t0, tick = time.perf_counter(), 0
    while any(not e.done for e in eps):
        live = [e for e in eps if not e.done]
        obs = [e.observation(tick, planner.needs_image) for e in live]
        outs = planner.plan_batch(obs)
        if len(outs) != len(obs):
            raise ValueError(f"planner {planner.name!r} returned {len(outs)} plans for {len(obs)} observations")
        for e, o, out in zip(live, obs, outs, strict=True):
            e.accept(o, out)
            if e.index < strip_episodes and tick % 4 == 0:
                from rbencore_nav.sim.strips import overlay_frame

                e.strip.append(overlay_frame(e.env, e.plan))
        for _ in range(per_tick):
            for e in live:
                if not e.done:
                    e.control_step(tracker, duration_s)
        tick += 1
    wall = time.perf_counter() - t0
    if strip_episodes > 0:
        from rbencore_nav.sim.strips import save_strips

        save_strips(Path(work_dir) / "strips", planner.name, [e.strip for e in eps[:strip_episodes]])
    for e in eps:
        e.env.close()
    params = {"planner": planner.name, "planner_params": planner.params(), "n_episodes": n_episodes, "seed": seed,
              "duration_s": duration_s, "env_id": env_id, "env_config": cfg, "tracker": tracker.to_dict()}
    return summarise_planner(planner.name, params, [e.outcome() for e in eps], wall)


def summarise_planner(name: str, params: Mapping[str, Any], outcomes: Sequence[EpisodeOutcome], wall_s: float
              ) -> ClosedLoopReport:
    """Aggregate episode outcomes into a :class:`ClosedLoopReport`."""
    n = len(outcomes)
    plans = sum(o.n_plans for o in outcomes)
    fails = sum(o.n_parse_failures for o in outcomes)
    fallback = sum(o.n_fallback for o in outcomes)

    def mean(attr: str) -> float:
        return float(np.mean([getattr(o, attr) for o in outcomes])) if n else float("nan")

    summary = {"crash_rate": mean("crashed"), "offroad_rate": mean("offroad"), "survival_s": mean("survival_s"),
               "progress_m": mean("progress_m"), "mean_speed": mean("mean_speed"),
               "mean_abs_jerk": mean("mean_abs_jerk"), "parse_failure_rate": fails / plans if plans else 0.0,
               "fallback_rate": fallback / plans if plans else 0.0,
               "latency_s": mean("latency_s"), "n_tokens": mean("n_tokens"), "wall_s": wall_s}
    counts = {"n_episodes": n, "n_crashed": sum(o.crashed for o in outcomes),
              "n_offroad": sum(o.offroad for o in outcomes), "n_plans": plans, "n_parse_failures": fails,
              "n_fallback": fallback}
    return ClosedLoopReport(name, dict(params), tuple(outcomes), summary, counts, env_block(dict(params)))


CSV_COLUMNS = ("planner", "n_episodes", "crash_pct", "offroad_pct", "survival_s", "progress_m", "mean_speed_mps",
               "mean_abs_jerk_mps3", "n_plans", "n_parse_failures", "n_fallback", "latency_ms", "n_tokens", "wall_s")
"""Columns of ``closed_loop.csv``: rates in percent (as in the table), one row per planner."""


def csv_rows(reports: Sequence[ClosedLoopReport]) -> list[dict[str, Any]]:
    """One :data:`CSV_COLUMNS` row per planner (rates in %, latency in ms, as the table shows them)."""
    rows = []
    for r in reports:
        s, c = r.summary, r.counts
        rows.append({"planner": r.planner, "n_episodes": c["n_episodes"], "crash_pct": 100 * s["crash_rate"],
                     "offroad_pct": 100 * s["offroad_rate"], "survival_s": s["survival_s"],
                     "progress_m": s["progress_m"], "mean_speed_mps": s["mean_speed"],
                     "mean_abs_jerk_mps3": s["mean_abs_jerk"], "n_plans": c["n_plans"],
                     "n_parse_failures": c["n_parse_failures"], "n_fallback": c.get("n_fallback", 0),
                     "latency_ms": 1000 * s["latency_s"], "n_tokens": s["n_tokens"], "wall_s": s["wall_s"]})
    return rows


def closed_loop_table(reports: Sequence[ClosedLoopReport]) -> Any:
    """The closed-loop results as a :class:`~rbencore_nav.evaluation.tables.TableData` (rates in %)."""
    from rbencore_nav.evaluation.tables import TableData

    rows = []
    for r in reports:
        s, c = r.summary, r.counts
        rows.append((r.planner, str(c["n_episodes"]), f"{100 * s['crash_rate']:.1f}", f"{100 * s['offroad_rate']:.1f}",
                     f"{s['survival_s']:.1f}", f"{s['progress_m']:.1f}", f"{s['mean_speed']:.1f}",
                     f"{s['mean_abs_jerk']:.2f}", f"{c['n_parse_failures']}/{c['n_plans']}",
                     f"{c.get('n_fallback', 0)}/{c['n_plans']}", f"{1000 * s['latency_s']:.1f}",
                     f"{s['n_tokens']:.0f}"))
    headers = ("planner", "episodes", "crash %", "off-road %", "survival s", "progress m", "speed m/s",
               "|jerk| m/s3", "parse fail", "fallback (CV)", "latency ms", "tokens")
    return TableData("closed loop (highway-env)", headers, 1, tuple(rows), ())


def format_table(reports: Sequence[ClosedLoopReport]) -> str:
    """The closed-loop table as text, one row per planner, sized to the terminal
    (:func:`rbencore_nav.evaluation.tables.render_rich`)."""
    from rbencore_nav.evaluation.tables import render_rich

    return render_rich(closed_loop_table(reports))


def fallback_warnings(reports: Sequence[ClosedLoopReport]) -> list[str]:
    """One line per planner that had plans replaced by the constant-velocity fallback (empty when none had)."""
    out = []
    for r in reports:
        c = r.counts
        if c.get("n_fallback", 0):
            out.append(f"planner {r.planner!r}: {c['n_fallback']} of {c['n_plans']} plans were replaced by the "
                       f"constant-velocity fallback ({c['n_parse_failures']} unparseable, "
                       f"{c['n_fallback'] - c['n_parse_failures']} non-finite); its row is partly constant velocity")
    return out
