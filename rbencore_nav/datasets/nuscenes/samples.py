"""Deterministic generator of Agent-Driver-style nuScenes language samples (synthetic, CI-sized).

Every record has the real layout and text formats of the Agent-Driver release (``token, ego, perception,
commonsense, experiences`` (None for ~20 %), ``reasoning`` and/or ``chain_of_thoughts``, ``planning_target``)
plus our extension fields ``ego_fut_traj``, ``ego_fut_mask`` and ``gt_boxes`` (documented in
:mod:`rbencore_nav.datasets.nuscenes.convert`) and ``calibrated_sensor`` (the front camera and LiDAR records in
nuScenes' ``calibrated_sensor`` layout: :mod:`rbencore_nav.datasets.nuscenes.camera`). The numbers come from a simple kinematic scene: a unicycle ego (speed, acceleration,
yaw rate, optional lane change) integrated at 20 Hz, and 0-4 constant-velocity objects whose boxes never
overlap the ego's future path (so GT replay never collides).

Rules used (approximations of the reference code, documented):
    * mission goal from the future: final x >= 2 m -> RIGHT, <= -2 m -> LEFT, else FORWARD;
    * ``chain_of_thoughts`` (rules): Agent-Driver's collision window (ego half-size 0.925 x 2.04 m, margins
      x 2.0 m / y 6.0 m, object ahead, constant-acceleration ego extrapolation) over the detected objects,
      and GPT-Driver's meta-action rule (speed eps 0.5 m/step, factor 2 for "quick", |x| < 2 forward,
      final |x| > 4 turn, else lane change);
    * ``reasoning`` (stands in for GPT): detected objects ahead within |x| < 5 m, y < 25 m (at most 3), the
      same plan; 30 % of records use ``Meta Action:`` and a lane change to the right may carry the prompt's
      typo "CHANE LANE TO RIGHT";
    * perception: each tool family (detection -> prediction -> occupancy -> map) chosen at random, with the
      reference windows (leading |x| < 3, 0 <= y < 10; front |x| < 5, 0 <= y < 20; surrounding |x|, |y| < 20);
      the leading-object prediction says "in 6s" (a reference text bug). Occupancy header text is ours.

Val record 0 carries the paper's App. D example texts (token :data:`PAPER_EXAMPLE_TOKEN`; ego block ours).
Output layout (``make_nuscenes_samples``)::

    data_samples_{train,val}.json  split.json  images/<token>.jpg (64 x 32 front views)
    metrics/gt_traj.pkl gt_traj_mask.pkl uniad_gt_seg.pkl stp3_gt_seg.pkl   (reference layout, val tokens)
    eval_bundle/                                                            (our bundle, val tokens)
"""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import atomic_write_json
from rbencore_nav.datasets.nuscenes.convert import boxes_occupancy
from rbencore_nav.metrics.planning.conventions import UNIAD

HORIZON, DT = UNIAD.horizon, UNIAD.dt  # future keyframes and the seconds between them
TRAFFIC_RULES = ("Avoid collision with other objects.", "Always drive on drivable regions.",
                 "Avoid driving on occupied regions.",
                 "Pay attention to your ego-states and historical trajectory when planning.",
                 "Maintain a safe distance from the objects in front of you.")
CLASSES = {  # name: (short name, width range, length range, speed range m/s)
    "vehicle.car": ("car", (1.8, 2.0), (4.2, 4.9), (0.0, 10.0)),
    "vehicle.truck": ("truck", (2.4, 2.8), (6.5, 9.0), (0.0, 8.0)),
    "vehicle.bicycle": ("bicycle", (0.5, 0.7), (1.6, 1.8), (0.0, 5.0)),
    "human.pedestrian.adult": ("pedestrian", (0.6, 0.75), (0.6, 0.9), (0.0, 1.5)),
}
PAPER_EXAMPLE_TOKEN = hashlib.sha256(b"rbencore paper App. D example").hexdigest()[:32]
PAPER_EXAMPLE_FUTURE = ((0.05, 4.55), (0.09, 9.14), (0.12, 12.84), (0.19, 17.51), (0.22, 22.14), (0.25, 26.60))
_NONE_ENTRY = " - Notable Objects: None\n   Potential Effects: None\n"


def _pts(points: Any, sep: str = ",") -> str:
    return "[" + ", ".join(f"({x:.2f}{sep}{y:.2f})" for x, y in np.asarray(points)) + "]"


@dataclass(frozen=True)
class Scene:
    """One synthetic keyframe (metres, current LiDAR frame: x right, y forward; times 0.5 s apart).

    Attributes:
        hist: (4, 2) past ego positions at -2.0 .. -0.5 s.
        fut: (6, 2) future ego positions at 0.5 .. 3.0 s.
        speed: Current speed (m/s). accel: longitudinal acceleration (m/s^2). yaw_rate: rad/s (+ = right).
        objects: ``[{"name", "x", "y", "w", "l", "yaw", "vx", "vy"}]`` at t = 0 (constant velocity).
    """

    hist: np.ndarray
    fut: np.ndarray
    speed: float
    accel: float
    yaw_rate: float
    objects: tuple[dict[str, Any], ...]

    def frames(self) -> list[list[dict[str, Any]]]:
        """The ``gt_boxes`` extension: 7 frames (t = 0 .. 3 s) of boxes moved along their velocities."""
        return [[{"name": o["name"], "x": round(o["x"] + o["vx"] * k * DT, 4),
                  "y": round(o["y"] + o["vy"] * k * DT, 4), "w": o["w"], "l": o["l"], "yaw": o["yaw"]}
                 for o in self.objects] for k in range(HORIZON + 1)]

    def object_future(self, o: dict[str, Any]) -> np.ndarray:
        """(6, 2) future centres of object ``o`` at 0.5 .. 3.0 s."""
        k = np.arange(1, HORIZON + 1)[:, None] * DT
        return np.array([o["x"], o["y"]]) + k * np.array([o["vx"], o["vy"]])


def _integrate(speed: float, accel: float, yaw_rate: float, t_end: float, lateral: float) -> np.ndarray:
    """Positions at multiples of 0.5 s up to ``t_end`` (sign gives direction) of a unicycle from the origin."""
    n = int(round(abs(t_end) / 0.05))
    step = 0.05 * np.sign(t_end)
    pos, psi, v, out = np.zeros(2), 0.0, speed, []
    for i in range(1, n + 1):
        v = max(0.0, v + accel * step) if step > 0 else max(0.0, v - accel * abs(step))
        psi += yaw_rate * step
        pos = pos + step * v * np.array([np.sin(psi), np.cos(psi)])
        if i % 10 == 0:
            t = i * 0.05
            shift = lateral * (3 * (t / 3.0) ** 2 - 2 * (t / 3.0) ** 3) if step > 0 else 0.0
            out.append(pos + np.array([shift, 0.0]))
    return np.array(out)


def _clear_of_ego(o: dict[str, Any], fut: np.ndarray) -> bool:
    path = np.vstack([np.zeros((1, 2)), fut])
    k = np.arange(HORIZON + 1)[:, None] * DT
    obj = np.array([o["x"], o["y"]]) + k * np.array([o["vx"], o["vy"]])
    return not np.any((np.abs(obj[:, 0] - path[:, 0]) < 3.2) & (np.abs(obj[:, 1] - path[:, 1]) < 7.0))


def _object(rng: np.random.Generator, speed: float, lead: bool) -> dict[str, Any]:
    name = "vehicle.car" if lead else str(rng.choice(list(CLASSES), p=[0.55, 0.1, 0.1, 0.25]))
    _, wr, lr, sr = CLASSES[name]
    x, y = (rng.uniform(-0.4, 0.4), rng.uniform(9.0, 22.0)) if lead else (rng.uniform(-14, 14), rng.uniform(-12, 35))
    if name.startswith("human"):
        heading = rng.uniform(-np.pi, np.pi)
        v = rng.uniform(*sr)
    else:
        oncoming = (not lead) and x < -3.5
        heading = -np.pi / 2 if oncoming else np.pi / 2
        v = speed + rng.uniform(-1.0, 1.5) if lead else rng.uniform(*sr)
    v = max(0.0, v)
    return {"name": name, "x": round(float(x), 3), "y": round(float(y), 3), "w": round(float(rng.uniform(*wr)), 2),
            "l": round(float(rng.uniform(*lr)), 2), "yaw": round(float(heading), 4),
            "vx": round(float(v * np.cos(heading)), 3), "vy": round(float(v * np.sin(heading)), 3)}


def make_scene(rng: np.random.Generator) -> Scene:
    """A random keyframe: ego motion (stop / cruise / turn / lane change) and 0-4 objects clear of its path."""
    kind = rng.choice(["stop", "straight", "turn", "lane"], p=[0.12, 0.5, 0.2, 0.18])
    speed = 0.0 if kind == "stop" else float(rng.uniform(2.0, 12.0))
    accel = 0.0 if kind == "stop" else float(rng.uniform(-1.2, 1.2))
    yaw = float(rng.uniform(0.12, 0.3) * rng.choice([-1, 1])) if kind == "turn" else float(rng.normal(0, 0.01))
    lateral = float(rng.uniform(2.5, 3.8) * rng.choice([-1, 1])) if kind == "lane" else 0.0
    fut = _integrate(speed, accel, yaw, 3.0, lateral)
    hist = _integrate(speed, accel, 0.5 * yaw, -2.0, 0.0)[::-1]
    objects: list[dict[str, Any]] = []
    for i in range(int(rng.integers(0, 5))):
        for _ in range(20):
            o = _object(rng, speed, lead=(i == 0 and rng.random() < 0.5))
            if _clear_of_ego(o, fut):
                objects.append(o)
                break
    return Scene(hist, fut, speed, accel, yaw, tuple(objects))


def mission_goal(fut: np.ndarray) -> str:
    """Command rule of the VAD converter / UniAD: final x >= 2 -> RIGHT, <= -2 -> LEFT, else FORWARD."""
    x = float(fut[-1, 0])
    return "RIGHT" if x >= 2.0 else "LEFT" if x <= -2.0 else "FORWARD"


def _diffs(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    his = np.diff(np.vstack([scene.hist, np.zeros((1, 2))]), axis=0)
    fut = np.diff(np.vstack([np.zeros((1, 2)), scene.fut]), axis=0)
    return his, fut


def ego_text(scene: Scene, rng: np.random.Generator, header: str = "Ego States") -> str:
    """The ``ego`` field (``%.2f`` values, per-0.5 s units as in ``functional_tools/ego_state.py``)."""
    his, _ = _diffs(scene)
    vx, vy = his[-1] + rng.normal(0, 0.01, 2)
    ax, ay = his[-1] - his[-2]
    can = (scene.accel + rng.normal(0, 0.1), scene.speed * scene.yaw_rate + rng.normal(0, 0.1))
    lines = [f"*****{header}:*****", "Current State:", f" - Velocity (vx,vy): ({vx:.2f},{vy:.2f})",
             f" - Heading Angular Velocity (v_yaw): ({scene.yaw_rate:.2f})",
             f" - Acceleration (ax,ay): ({ax:.2f},{ay:.2f})", f" - Can Bus: ({can[0]:.2f},{can[1]:.2f})",
             f" - Heading Speed: ({scene.speed * DT + rng.normal(0, 0.02):.2f})",
             f" - Steering: ({-scene.yaw_rate * 4.0 + rng.normal(0, 0.02):.2f})",
             f"Historical Trajectory (last 2 seconds): {_pts(scene.hist)}", f"Mission Goal: {mission_goal(scene.fut)}"]
    return "\n".join(lines) + "\n"


_DETECTION_TOOLS = {  # variant: (header, line prefix, window)
    "leading": ("Leading object detections:", "Leading object detected",
                lambda x, y: abs(x) < 3.0 and 0.0 <= y < 10.0),
    "front": ("Front object detections:", "Front object detected", lambda x, y: abs(x) < 5.0 and 0.0 <= y < 20.0),
    "surrounding": ("Surrounding object detections:", "Surrounding object detected",
                    lambda x, y: abs(x) < 20.0 and abs(y) < 20.0),
}


def _short(name: str) -> str:
    return CLASSES[name][0]


def perception_text(scene: Scene, rng: np.random.Generator) -> tuple[str, list[int]]:
    """The ``perception`` field and the ids of the detected objects (inputs of the rule-based CoT)."""
    parts, detected = [], []
    if rng.random() < 0.8:
        variant = str(rng.choice(list(_DETECTION_TOOLS), p=[0.2, 0.5, 0.3]))
        header, prefix, window = _DETECTION_TOOLS[variant]
        detected = [i for i, o in enumerate(scene.objects) if window(o["x"], o["y"])]
        if detected:
            lines = [f"{prefix}, object type: {_short(scene.objects[i]['name'])}, object id: {i}, position: "
                     f"({scene.objects[i]['x']:.2f}, {scene.objects[i]['y']:.2f}), size: "
                     f"({scene.objects[i]['w']:.2f}, {scene.objects[i]['l']:.2f})" for i in detected]
            parts.append("\n".join([header, *lines]))
        if detected and rng.random() < 0.7:
            horizon = "6s" if variant == "leading" else "3s"  # the reference's leading-object text bug
            lines = [f"Object type: {_short(scene.objects[i]['name'])}, object id: {i}, future waypoint coordinates "
                     f"in {horizon}: {_pts(scene.object_future(scene.objects[i]), sep=', ')}" for i in detected]
            parts.append("\n".join(["Future trajectories for specific objects:", *lines]))
    if scene.objects and rng.random() < 0.3:
        o = scene.objects[int(rng.integers(len(scene.objects)))]
        parts.append(f"Occupancy information:\nLocation ({o['x']:.2f}, {o['y']:.2f}) is occupied at timestep 0")
    if rng.random() < 0.9:
        left, right = (0.5 * int(rng.integers(1, 20)) for _ in range(2))
        parts.append("Distance to both sides of road shoulders of current ego-vehicle location:\n"
                     f"Current ego-vehicle's distance to left shoulder is {left}m and right shoulder is {right}m")
    return "*****Perception Results:*****\n" + "".join(p + "\n\n" for p in parts), detected


def meta_action(scene: Scene) -> str:
    """GPT-Driver / Agent-Driver ``generate_meta_action`` rule, upper-cased (no trailing newline)."""
    his, fut = _diffs(scene)
    cur, end, eps = float(np.linalg.norm(his[-1])), float(np.linalg.norm(fut[-1])), 0.5
    if cur < eps and end < eps:
        return "STOP"
    if end < eps:
        speed = "a deceleration to zero"
    elif abs(end - cur) < eps:
        speed = "a constant speed"
    elif cur > end:
        speed = "a quick deceleration" if cur > 2 * end else "a deceleration"
    else:
        speed = "a quick acceleration" if end > 2 * cur else "an acceleration"
    x_end = float(scene.fut[-1, 0])
    if (np.abs(scene.fut[:, 0]) < 2.0).all():
        behaviour = "move forward"
    elif x_end < 0:
        behaviour = "turn left" if abs(x_end) > 4.0 else "change lane to left"
    else:
        behaviour = "turn right" if abs(x_end) > 4.0 else "change lane to right"
    return f"{behaviour} with {speed}".upper()


def _entry(o: dict[str, Any], target: np.ndarray, t: float) -> str:
    return (f" - Notable Objects: {_short(o['name'])} at ({o['x']:.2f},{o['y']:.2f}), moving to "
            f"({target[0]:.2f},{target[1]:.2f}) at {t} second\n"
            f"   Potential Effects: within the safe zone of the ego-vehicle at {t} second\n")


def collidable_entries(scene: Scene, detected: list[int]) -> str:
    """Agent-Driver's rule-based notable objects (see module docstring); the ``None`` layout when empty."""
    his, _ = _diffs(scene)
    (vx, vy), (ax, ay) = his[-1], his[-1] - his[-2]
    velos = [[0.0, 0.0]] + [[vx + k * ax, max(vy + k * ay, 0.0)] for k in range(HORIZON)]
    ego = np.cumsum(velos, axis=0)
    out = ""
    for i in detected:
        o = scene.objects[i]
        traj = np.vstack([[o["x"], o["y"]], scene.object_future(o)])
        if (traj[:, 1] <= 0).all():
            continue
        for t in range(HORIZON + 1):
            dx, dy = abs(ego[t, 0] - traj[t, 0]), traj[t, 1] - ego[t, 1]
            if dx < 0.925 + o["w"] / 2 + 2.0 and 0 < dy < 2.04 + o["l"] / 2 + 6.0:
                out += _entry(o, traj[t], t * DT)
                break
    return out or _NONE_ENTRY


def notable_entries(scene: Scene, detected: list[int]) -> str:
    """Stand-in for the GPT notable objects: detected objects ahead within |x| < 5, y < 25 (at most 3)."""
    ahead = [i for i in detected if abs(scene.objects[i]["x"]) < 5.0 and 0.0 < scene.objects[i]["y"] < 25.0][:3]
    out = ""
    for i in ahead:
        o = scene.objects[i]
        traj = np.vstack([[o["x"], o["y"]], scene.object_future(o)])
        t = int(np.argmin(np.abs(traj[:, 1] - np.vstack([np.zeros((1, 2)), scene.fut])[:, 1])))
        out += _entry(o, traj[t], t * DT)
    return out or _NONE_ENTRY


def cot_text(entries: str, plan: str, key: str = "Driving Plan") -> str:
    """A ``chain_of_thoughts`` / ``reasoning`` field: header, Thoughts, entries, plan line."""
    return f"*****Chain of Thoughts Reasoning:*****\nThoughts:\n{entries}{key}: {plan}\n"


def experience_text(fut: np.ndarray, rng: np.random.Generator) -> str:
    """The ``experiences`` field: a noisy copy of the future as the retrieved trajectory."""
    noisy = fut + rng.normal(0, 0.06, fut.shape) * np.arange(1, 7)[:, None]
    return ("*****Past Driving Experience for Reference:*****\n"
            f"Most similar driving experience from memory with confidence score: {rng.uniform(0.3, 1.0):.2f}:\n"
            f"The planned trajectory in this experience for your reference:\n{_pts(noisy)}\n")


def planning_text(fut: np.ndarray) -> str:
    """The ``planning_target`` field."""
    return f"Planned Trajectory:\n{_pts(fut)}"


def commonsense_text() -> str:
    """The fixed ``commonsense`` field."""
    return "\n*****Traffic Rules:*****\n" + "".join(f"- {r}\n" for r in TRAFFIC_RULES)


def make_record(token: str, scene: Scene, rng: np.random.Generator) -> dict[str, Any]:
    """One annotation record in the released layout plus our extension fields."""
    header = "Ego-States" if rng.random() < 0.2 else "Ego States"
    ego = ego_text(scene, rng, header)
    perception, detected = perception_text(scene, rng)
    experiences = experience_text(scene.fut, rng) if rng.random() < 0.8 else None
    plan, which = meta_action(scene), rng.random()
    record: dict[str, Any] = {"token": token, "ego": ego, "perception": perception,
                              "commonsense": commonsense_text(), "experiences": experiences}
    if which >= 0.1:  # 10 % carry only chain_of_thoughts
        gpt_plan = plan.replace("CHANGE LANE TO RIGHT", "CHANE LANE TO RIGHT") if rng.random() < 0.5 else plan
        key = "Meta Action" if rng.random() < 0.3 else "Driving Plan"
        record["reasoning"] = cot_text(notable_entries(scene, detected), gpt_plan, key)
    if which < 0.1 or which >= 0.2:  # 10 % carry only reasoning
        record["chain_of_thoughts"] = cot_text(collidable_entries(scene, detected), plan)
    record["planning_target"] = planning_text(scene.fut)
    record.update(_extension(scene))
    return record


def _extension(scene: Scene) -> dict[str, Any]:
    fut = np.vstack([np.zeros((1, 2)), scene.fut])
    return {"ego_fut_traj": np.round(fut, 5).tolist(), "ego_fut_mask": [1] * 6, "gt_boxes": scene.frames()}


def paper_example_record(rng: np.random.Generator) -> dict[str, Any]:
    """The paper's App. D example texts (mission goal, perception, experience, CoT, plan, trajectory).

    The ego block is ours (the paper does not show it): a scene whose future is the example trajectory.
    """
    fut = np.array(PAPER_EXAMPLE_FUTURE)
    hist = np.array([[-0.20, -18.2], [-0.15, -13.65], [-0.10, -9.1], [-0.05, -4.55]])
    scene = Scene(hist, fut, speed=9.1, accel=0.0, yaw_rate=0.0, objects=())
    none_cot = cot_text(_NONE_ENTRY, "STOP")
    return {"token": PAPER_EXAMPLE_TOKEN, "ego": ego_text(scene, rng),
            "perception": ("*****Perception Results:*****\n"
                           "Distance to both sides of road shoulders of current ego-vehicle location:\n"
                           "Current ego-vehicle's distance to left shoulder is 5.5m and right shoulder is 1.5m\n\n"),
            "commonsense": commonsense_text(),
            "experiences": ("*****Past Driving Experience for Reference:*****\n"
                            "Most similar driving experience from memory with confidence score: 1.00:\n"
                            "The planned trajectory in this experience for your reference:\n"
                            "[(-0.00,0.00), (-0.00,0.00), (-0.00,-0.00), (-0.00,0.16), (-0.01,0.60), (0.01,1.40)]\n"),
            "reasoning": none_cot, "chain_of_thoughts": none_cot, "planning_target": planning_text(fut),
            **_extension(scene)}


_COLOURS = {"car": (200, 40, 40), "truck": (40, 60, 200), "bicycle": (230, 200, 40), "pedestrian": (40, 180, 60)}


IMAGE_SIZE = (64, 32)  # front views, W x H px
CAMERA_HEIGHT_M = 1.5
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)  # about nuScenes' LIDAR_TOP; the camera sits below it (same x, y)


def calibrated_sensors(size: tuple[int, int] = IMAGE_SIZE) -> dict[str, dict[str, Any]]:
    """The extension field ``calibrated_sensor``: nuScenes ``calibrated_sensor`` records of the camera that
    :func:`front_image` renders with (focal W/2 px, principal point (W/2, 0.45 H), optical axis level and forward,
    :data:`CAMERA_HEIGHT_M` above the ground, straight below the LiDAR) and of the LiDAR whose frame the
    trajectories use (x right, y forward: a -90 degree yaw from the ego frame). Read by
    :class:`rbencore_nav.datasets.nuscenes.camera.FrontCamera`."""
    w, h = size
    r = 0.5 ** 0.5
    return {"CAM_FRONT": {"translation": [LIDAR_TRANSLATION[0], LIDAR_TRANSLATION[1], CAMERA_HEIGHT_M],
                          "rotation": [0.5, -0.5, 0.5, -0.5],  # camera (x right, y down, z forward) -> ego
                          "camera_intrinsic": [[w / 2, 0.0, w / 2], [0.0, w / 2, 0.45 * h], [0.0, 0.0, 1.0]]},
            "LIDAR_TOP": {"translation": list(LIDAR_TRANSLATION), "rotation": [r, 0.0, 0.0, -r],
                          "camera_intrinsic": []}}


def front_image(scene: Scene, path: Path, size: tuple[int, int] = IMAGE_SIZE) -> None:
    """A tiny pinhole front view (focal = W/2 px, camera 1.5 m high): sky, road, lane lines, object boxes
    (the camera of :func:`calibrated_sensors`)."""
    from PIL import Image, ImageDraw

    w, h = size
    horizon, f = h * 0.45, w / 2
    img = Image.new("RGB", size, (135, 180, 225))
    draw = ImageDraw.Draw(img)
    draw.rectangle([0, horizon, w, h], fill=(90, 140, 70))
    near = f * CAMERA_HEIGHT_M / 2.0  # image rows below the horizon at y = 2 m

    def col(x: float, y: float) -> float:
        return w / 2 + f * x / y

    draw.polygon([(col(-5, 2), horizon + near), (w / 2, horizon), (col(5, 2), horizon + near)], fill=(80, 80, 85))
    for lane_x in (-1.75, 1.75):
        draw.line([(col(lane_x, 2), horizon + near), (w / 2, horizon)], fill=(235, 235, 235), width=1)
    for o in sorted(scene.objects, key=lambda o: -o["y"]):
        if o["y"] < 1.0:
            continue
        bottom, height = horizon + f * CAMERA_HEIGHT_M / o["y"], f * (1.7 if o["name"] != "vehicle.truck" else 3.0) / o["y"]
        half = f * max(o["w"], 0.5) / (2 * o["y"])
        draw.rectangle([col(o["x"], o["y"]) - half, bottom - height, col(o["x"], o["y"]) + half, bottom],
                       fill=_COLOURS[_short(o["name"])])
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, format="JPEG", quality=85)


@dataclass(frozen=True)
class NuscenesSamples:
    """Paths and tokens of a generated sample folder.

    Attributes:
        root: The output folder. train / val: annotation files. split: ``split.json``. images: image folder.
        metrics: reference-layout metric folder. eval_bundle: our planning GT bundle folder.
        train_tokens / val_tokens: tokens per split (val starts with :data:`PAPER_EXAMPLE_TOKEN`).
    """

    root: Path
    train: Path
    val: Path
    split: Path
    images: Path
    metrics: Path
    eval_bundle: Path
    train_tokens: tuple[str, ...]
    val_tokens: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable paths and token lists."""
        return {k: (str(v) if isinstance(v, Path) else list(v)) for k, v in self.__dict__.items()}


def _token(seed: int, split: str, i: int) -> str:
    return hashlib.sha256(f"rbencore-nuscenes-sample/{seed}/{split}/{i}".encode()).hexdigest()[:32]


def write_reference_metrics(folder: Path, records: list[dict[str, Any]]) -> None:
    """Reference-layout GT pickles (Agent-Driver ``data/metrics/``; ``docs/metrics.md``) for ``records``."""
    traj, mask, uniad, stp3 = {}, {}, {}, {}
    for r in records:
        fut = np.asarray(r["ego_fut_traj"], dtype=np.float64)[1:]
        traj[r["token"]] = fut[None]
        mask[r["token"]] = np.repeat(np.asarray(r["ego_fut_mask"], dtype=np.float64)[:, None], 2, axis=1)[None]
        occ_now, occ3_now = boxes_occupancy(r["gt_boxes"], r["token"], include_current=True)
        uniad[r["token"]] = occ_now[None]
        stp3[r["token"]] = np.ascontiguousarray(occ3_now[:, ::-1, :])[None]  # stored row-flipped (see evaluation.reference_files)
    folder.mkdir(parents=True, exist_ok=True)
    for name, obj in (("gt_traj.pkl", traj), ("gt_traj_mask.pkl", mask), ("uniad_gt_seg.pkl", uniad),
                      ("stp3_gt_seg.pkl", stp3)):
        with open(folder / name, "wb") as fh:
            pickle.dump(obj, fh, protocol=4)


def _write_bundle(folder: Path, records: list[dict[str, Any]], seed: int) -> None:
    from rbencore_nav.evaluation.gt_bundle import save_planning_bundle

    occs = [boxes_occupancy(r["gt_boxes"], r["token"]) for r in records]
    save_planning_bundle(folder, [r["token"] for r in records],
                         np.stack([np.asarray(r["ego_fut_traj"], dtype=np.float64)[1:] for r in records]),
                         np.stack([np.repeat(np.asarray(r["ego_fut_mask"])[:, None], 2, axis=1) for r in records]),
                         np.stack([o[0] for o in occs]), occ_stp3=np.stack([o[1] for o in occs]),
                         meta={"source": "rbencore_nav.datasets.nuscenes.samples (synthetic)", "seed": seed})


def make_nuscenes_samples(out_dir: str | Path, n_train: int = 24, n_val: int = 12, seed: int = 0) -> NuscenesSamples:
    """Generate the synthetic sample folder (layout in the module docstring); same arguments -> same bytes.

    Args:
        out_dir: Output folder (created; existing files are overwritten).
        n_train: Train records.
        n_val: Val records (>= 1; record 0 is the paper's App. D example).
        seed: Seed.

    Returns:
        The :class:`NuscenesSamples` paths.
    """
    if n_train < 0 or n_val < 1:
        raise ValueError(f"need n_train >= 0 and n_val >= 1, got {n_train}, {n_val}")
    root = Path(out_dir)
    records: dict[str, list[dict[str, Any]]] = {"train": [], "val": []}
    for split, n in (("train", n_train), ("val", n_val)):
        for i in range(n):
            rng = np.random.default_rng([seed, 0 if split == "train" else 1, i])
            if split == "val" and i == 0:
                rec, scene = paper_example_record(rng), None
            else:
                scene = make_scene(rng)
                rec = make_record(_token(seed, split, i), scene, rng)
            front_image(scene or Scene(np.zeros((4, 2)), np.zeros((6, 2)), 0, 0, 0, ()),
                        root / "images" / f"{rec['token']}.jpg")
            rec["calibrated_sensor"] = calibrated_sensors()
            records[split].append(rec)
    for split in ("train", "val"):
        atomic_write_json(root / f"data_samples_{split}.json", records[split])
    tokens = {s: tuple(r["token"] for r in records[s]) for s in records}
    atomic_write_json(root / "split.json", {"train": list(tokens["train"]), "val": list(tokens["val"]),
                                            "val_all": list(tokens["val"])}, indent=None)
    write_reference_metrics(root / "metrics", records["val"])
    _write_bundle(root / "eval_bundle", records["val"], seed)
    return NuscenesSamples(root, root / "data_samples_train.json", root / "data_samples_val.json",
                           root / "split.json", root / "images", root / "metrics", root / "eval_bundle",
                           tokens["train"], tokens["val"])
