"""Context and primitive texts from simulator truth, in the Agent-Driver text style, kept short.

All positions in the texts are in the ego frame of :mod:`rbencore_nav.datasets.highway.frames` (x right, y forward,
metres, origin at the ego now); speeds in m/s. The mission goal never appears in the context text.

Length matters on the embedded CPU demo: attention cost grows with the square of the sequence, and every sampled
token is a chance for a small model to derail a posterior candidate. The texts keep Agent-Driver's block
structure (ego-state block, ``- Notable Objects / Potential Effects`` blocks, the experience trajectory) but drop
redundant lines, name only the nearest car, round positions to whole metres and write the retrieved experience
at 1, 2 and 3 s with one decimal. With the tiny tokenizer (digits split one by one) the all-primitives reasoning
is about 130 tokens; the trajectory adds 75.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from rbencore_nav.core.records import DRIVING_DT, PrimitiveType, primitive_set

WEATHER = PrimitiveType("Weather", "<What is the weather like?>", "driving", "question",
                        "Distractor: random weather text unrelated to the driving decision.")
HIGHWAY_PRIMITIVES: tuple[PrimitiveType, ...] = primitive_set("driving", extra=[WEATHER])

PRIMITIVE_ROLES: dict[str, str] = {
    "Mission Goal": "informative", "Driving Plan": "informative", "Notable Objects": "informative",
    "Collidable Objects": "informative", "Perception": "redundant", "Experience": "noisy", "Weather": "distractor",
}
"""The designed role of each highway primitive, fixed before any test-split evaluation:

* informative -- Mission Goal and Driving Plan come from the expert's future, and the expert (IDM/MOBIL) is a
  function of the state the context lists, so they are predictable from C in principle; Notable Objects (the
  ego-lane leader, its gap and closing speed) and Collidable Objects (cars whose future boxes meet the
  headway-inflated ego path) are computations over the listed cars;
* redundant -- Perception restates the context's perception block;
* noisy -- Experience is the future of the nearest training scene of another episode (similar, not the same);
* distractor -- Weather is random text, independent of everything else.
"""

GOAL_THRESHOLD_M = 1.5
"""|lateral offset at 3 s| above this is a lane change [m]."""
SPEED_THRESHOLD_MS = 1.5
"""|speed change over 3 s| above this is an acceleration / deceleration [m/s]."""
GOALS = ("KEEP LANE", "CHANGE LANE LEFT", "CHANGE LANE RIGHT")
SPEED_LABELS = ("CONSTANT SPEED", "ACCELERATION", "DECELERATION")


@dataclass(frozen=True)
class EgoState:
    """Current ego state (road-aligned).

    Attributes:
        speed: Speed [m/s].
        yaw: Heading relative to the road [rad], positive to the right.
        yaw_rate: Heading rate [rad/s], positive turning right.
        accel: Commanded longitudinal acceleration [m/s^2].
        steering: Steering angle [rad], positive to the right.
    """

    speed: float
    yaw: float
    yaw_rate: float
    accel: float
    steering: float

    def to_dict(self) -> dict[str, float]:
        """The record as a JSON-ready dict (the inverse of :meth:`from_dict`)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EgoState:
        """The record read back from :meth:`to_dict`'s dict."""
        return cls(**{f.name: float(d[f.name]) for f in fields(cls)})


def _pts(points: np.ndarray) -> str:
    return "[" + ", ".join(f"({x:.2f},{y:.2f})" for x, y in np.asarray(points, dtype=np.float64)) + "]"


@dataclass(frozen=True)
class SceneView:
    """What a perception stack tells the planner about the road and the other cars (ego frame).

    Attributes:
        lane: Ego lane index (0 = leftmost).
        n_lanes: Lanes of the road.
        cars: ``(M, 4)`` other cars ``x, y`` [m], speed [m/s], lane index.
    """

    lane: int
    n_lanes: int
    cars: np.ndarray


PERCEPTION_SLOTS = (("same lane", "ahead", 0, 1), ("left lane", "ahead", -1, 1), ("left lane", "behind", -1, -1),
                    ("right lane", "ahead", 1, 1), ("right lane", "behind", 1, -1))
"""``(lane words, side words, lane offset, sign of y)`` of the listed cars, in the order they are listed: the car
ahead in the ego lane and the nearest car ahead of and behind the ego in each adjacent lane."""
AHEAD_RANGE_M = 80.0
"""Cars ahead are listed up to this distance [m]."""
BEHIND_RANGE_M = 30.0
"""Cars behind are listed up to this distance [m]."""


def perception_slots(scene: SceneView) -> list[tuple[str, str, float, float, float]]:
    """The listed cars: ``(lane words, side words, x, y, speed)`` per :data:`PERCEPTION_SLOTS` entry that has one."""
    cars = np.asarray(scene.cars, dtype=np.float64).reshape(-1, 4)
    out = []
    for lane_words, side_words, dl, sign in PERCEPTION_SLOTS:
        lane = scene.lane + dl
        if not 0 <= lane < scene.n_lanes:
            continue
        limit = AHEAD_RANGE_M if sign > 0 else BEHIND_RANGE_M
        d = cars[:, 1] * sign
        idx = np.flatnonzero((cars[:, 3] == lane) & (d > 0) & (d <= limit))
        if idx.size:
            i = idx[np.argsort(d[idx], kind="stable")[0]]
            out.append((lane_words, side_words, float(cars[i, 0]), float(cars[i, 1]), float(cars[i, 2])))
    return out


def perception_context_text(scene: SceneView) -> str:
    """The perception block of the context (GPT-Driver's "Perception and Prediction" role, kept short): the ego
    lane and the listed cars' ego-frame positions (whole metres) and speeds (m/s, whole)."""
    lines = ["*****Perception:*****", f"Lane {scene.lane + 1} of {scene.n_lanes}"]
    for lane_words, side_words, x, y, v in perception_slots(scene):
        lines.append(f" - {lane_words} {side_words}: ({x:.0f},{y:.0f}), {v:.0f} m/s")
    if len(lines) == 2:
        lines.append(" - no car nearby")
    return "\n".join(lines)


def context_text(state: EgoState, history: np.ndarray, scene: SceneView | None = None) -> str:
    """The model's text context: Agent-Driver ego block without the Mission Goal line.

    Velocity is in metres per 0.5 s and the (ax, ay) acceleration is the difference of the last two history
    displacements, as in GPT-Driver / Agent-Driver; Can Bus is (lateral, longitudinal) acceleration in m/s^2.
    Agent-Driver's "Current State:" header, Heading Speed (= vy here) and Steering (a function of the heading rate)
    lines are left out and the history has one decimal. With ``scene``, the perception block
    (:func:`perception_context_text`) follows.

    Args:
        state: The current ego state.
        history: ``(4, 2)`` ego-frame positions at -2.0 ... -0.5 s [m].
        scene: What perception reports about the lanes and other cars (None: ego state only).
    """
    h = np.asarray(history, dtype=np.float64)
    steps = np.diff(np.vstack([h, np.zeros((1, 2))]), axis=0)
    ax, ay = steps[-1] - steps[-2]
    vx, vy = DRIVING_DT * state.speed * np.sin(state.yaw), DRIVING_DT * state.speed * np.cos(state.yaw)  # m per step
    hist = "[" + ", ".join(f"({x:.1f},{y:.1f})" for x, y in h) + "]"
    return "\n".join([
        "*****Ego States:*****",
        f" - Velocity (vx,vy): ({vx:.2f},{vy:.2f})",
        f" - Heading Angular Velocity (v_yaw): ({state.yaw_rate:.2f})",
        f" - Acceleration (ax,ay): ({ax:.2f},{ay:.2f})",
        f" - Can Bus: ({state.speed * state.yaw_rate:.2f},{state.accel:.2f})",
        f"Historical Trajectory (last 2 seconds): {hist}",
        *([perception_context_text(scene)] if scene is not None else []),
    ])


def mission_goal(future: np.ndarray) -> str:
    """``KEEP LANE`` / ``CHANGE LANE LEFT`` / ``CHANGE LANE RIGHT`` from the lateral offset at 3 s."""
    return _three_way(float(np.asarray(future)[-1, 0]), GOAL_THRESHOLD_M,
                      ("CHANGE LANE RIGHT", "CHANGE LANE LEFT", "KEEP LANE"))


def speed_label(speed_now: float, speed_3s: float) -> str:
    """``ACCELERATION`` / ``DECELERATION`` / ``CONSTANT SPEED`` from the 3 s speed change."""
    return _three_way(speed_3s - speed_now, SPEED_THRESHOLD_MS, ("ACCELERATION", "DECELERATION", "CONSTANT SPEED"))


def _three_way(value: float, threshold: float, labels: tuple[str, str, str]) -> str:
    """``labels[0]`` above ``+threshold``, ``labels[1]`` below ``-threshold``, else ``labels[2]`` (bounds excluded)."""
    if value > threshold:
        return labels[0]
    if value < -threshold:
        return labels[1]
    return labels[2]


def driving_plan(goal: str, speed: str) -> str:
    """E.g. ``CHANGE LANE RIGHT WITH DECELERATION``."""
    return f"{goal} WITH {speed}"


def perception_text(scene: SceneView) -> str:
    """The Perception primitive: a restatement of the context's perception block (the redundant primitive of the
    miniature): the ego lane, how many cars are listed and the nearest of them."""
    slots = perception_slots(scene)
    head = f"Lane {scene.lane + 1} of {scene.n_lanes}; {len(slots)} cars listed"
    if not slots:
        return head
    lane_words, side_words, x, y, _v = min(slots, key=lambda s: np.hypot(s[2], s[3]))
    return f"{head}; nearest: {lane_words} {side_words} at ({x:.0f},{y:.0f})"


def _objects_block(obj: str | None, effect: str | None) -> str:
    return f" - Notable Objects: {obj or 'None'}\n   Potential Effects: {effect or 'None'}"


def notable_text(leader: Sequence[float] | None, ego_speed: float, max_gap: float = 60.0) -> str:
    """The ego-lane leader: position, gap, speed and closing speed (or None).

    Args:
        leader: ``(x, y, speed, gap)`` of the nearest car ahead in the ego lane [m, m, m/s, m], or None.
        ego_speed: Ego speed [m/s].
        max_gap: Leaders farther than this are not notable [m].
    """
    if leader is None or leader[3] > max_gap:
        return _objects_block(None, None)
    x, y, v, gap = (float(a) for a in leader)
    closing = ego_speed - v
    obj = f"car ahead, gap {gap:.0f}m, closing {closing:.1f}m/s"
    effect = "slow down or change lane" if closing > 0.5 and gap / closing < 6.0 else "keep distance"
    return _objects_block(obj, effect)


def collidable_text(hits: Sequence[tuple[np.ndarray, np.ndarray, float]], max_objects: int = 1) -> str:
    """Cars whose future boxes overlap the (headway-inflated) constant-speed ego path.

    Args:
        hits: ``(position now (2,), position at the hit (2,), hit time [s])`` per car, earliest first.
        max_objects: Cars listed at most.
    """
    if not hits:
        return _objects_block(None, None)
    blocks = []
    for now, _then, t in list(hits)[:max_objects]:
        obj = f"car at ({now[0]:.0f},{now[1]:.0f})"
        blocks.append(_objects_block(obj, f"in the safe zone at {t:.1f}s"))
    return "\n".join(blocks)


def experience_text(confidence: float, future: np.ndarray) -> str:
    """Agent-Driver's retrieved-experience block, shortened: its confidence and the retrieved future at 1, 2 and
    3 s (one decimal)."""
    pts = "[" + ", ".join(f"({x:.1f},{y:.1f})" for x, y in np.asarray(future, dtype=np.float64)[1::2]) + "]"
    return f"Similar experience (confidence {confidence:.2f}): {pts}"


_CONDITIONS = ("clear sky", "sunny", "overcast", "light rain", "heavy rain", "fog", "drizzle", "light snow")
_WINDS = ("calm", "a light breeze", "gusty wind", "strong wind")
_FEEL = ("pleasant", "gloomy", "crisp", "muggy", "bleak", "mild")


def weather_text(rng: np.random.Generator) -> str:
    """A random weather description (the distractor primitive); consumes 4 draws of ``rng``."""
    cond = _CONDITIONS[int(rng.integers(len(_CONDITIONS)))]
    temp = int(rng.integers(-5, 36))
    wind = _WINDS[int(rng.integers(len(_WINDS)))]
    feel = _FEEL[int(rng.integers(len(_FEEL)))]
    return f"{cond.capitalize()}, {temp} C, {wind}; it feels {feel}."
