"""A tiny nuScenes dataroot in the table format nuscenes-devkit loads, for ``convert nuscenes --dataroot`` tests.

``write_dataroot(root)`` writes ``root/<version>/*.json`` (category, attribute, visibility, instance, sensor,
calibrated_sensor, ego_pose, log, scene, sample, sample_data, sample_annotation, map), a map mask PNG and one tiny
CAM_FRONT JPEG per keyframe: two scenes of 4 and 3 keyframes at 2 Hz, a car, a truck, a pedestrian and a barrier
moving in the global frame, the ego driving forward while turning slowly, and a LIDAR_TOP mounted like nuScenes'
(0.94 m ahead, 1.84 m up, yawed -90 deg so that lidar x points right and y forward).

It also returns, for each keyframe, the ``gt_boxes`` extension computed here independently of the devkit (plain
numpy, yaw-only rotations): the boxes of that keyframe and the next six, moved from the global frame into the
keyframe's LiDAR frame, ``None`` past the scene end.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

LIDAR_T = np.array([0.94, 0.0, 1.84])
LIDAR_YAW = -np.pi / 2
# (instance, category, size [w, l, h], global start (x, y), velocity (m/s), yaw (rad))
OBJECTS = (("car", "vehicle.car", (1.9, 4.6, 1.6), (612.0, 1408.0), (3.0, 1.0), 0.3),
           ("truck", "vehicle.truck", (2.5, 9.0, 3.2), (590.0, 1402.0), (4.0, 0.8), 0.2),
           ("ped", "human.pedestrian.adult", (0.7, 0.8, 1.8), (603.0, 1396.0), (0.2, 1.2), 1.5),
           ("barrier", "movable_object.barrier", (2.0, 0.5, 1.0), (606.0, 1404.0), (0.0, 0.0), 0.0))
SCENES = (("scene-0001", 4, (600.0, 1400.0), 0.25), ("scene-0002", 3, (1200.0, 800.0), -0.6))


def quat(yaw: float) -> list[float]:
    """``[w, x, y, z]`` of a rotation by ``yaw`` about z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Dataroot:
    """What :func:`write_dataroot` wrote: the folder, version, keyframe tokens, front images and expected boxes."""

    root: Path
    version: str
    tokens: tuple[str, ...]
    front_images: dict[str, Path]
    gt_boxes: dict[str, list[list[dict[str, Any]] | None]]


def _keyframes() -> list[dict[str, Any]]:
    """Per keyframe: token, scene, index, timestamp (us), ego translation and yaw, global boxes."""
    out = []
    for s, (scene, n, start, yaw0) in enumerate(SCENES):
        for k in range(n):
            t = 0.5 * k
            yaw = yaw0 + 0.08 * k
            ego = np.array([start[0] + 5.0 * t * np.cos(yaw0), start[1] + 5.0 * t * np.sin(yaw0), 0.0])
            boxes = [{"instance": f"{scene}-{name}", "name": cat, "size": size,
                      "xy": (start[0] - 600.0 + x0 + vx * t, start[1] - 1400.0 + y0 + vy * t),
                      "yaw": float(yaw_o + 0.05 * k)}
                     for name, cat, size, (x0, y0), (vx, vy), yaw_o in OBJECTS]
            out.append({"token": f"s{s}k{k}", "scene": scene, "k": k, "n": n, "ts": 1_600_000_000_000_000 +
                        s * 10 ** 8 + k * 500_000, "ego": ego, "yaw": yaw, "boxes": boxes})
    return out


def expected_gt_boxes(frames: list[dict[str, Any]], i: int) -> list[list[dict[str, Any]] | None]:
    """The ``gt_boxes`` of keyframe ``i``: frames i..i+6 in keyframe i's LiDAR frame (None past the scene end)."""
    cur = frames[i]
    r_ego, r_lidar = _rot(cur["yaw"]), _rot(LIDAR_YAW)
    out: list[list[dict[str, Any]] | None] = []
    for j in range(7):
        if cur["k"] + j >= cur["n"]:
            out.append(None)
            continue
        boxes = []
        for b in frames[i + j]["boxes"]:
            p = np.array([b["xy"][0], b["xy"][1], 1.0])
            p_lidar = r_lidar.T @ (r_ego.T @ (p - cur["ego"]) - LIDAR_T)
            boxes.append({"name": b["name"], "x": float(p_lidar[0]), "y": float(p_lidar[1]), "w": b["size"][0],
                          "l": b["size"][1], "yaw": float(b["yaw"] - cur["yaw"] - LIDAR_YAW)})
        out.append(boxes)
    return out


def write_dataroot(root: str | Path, version: str = "v1.0-mini") -> Dataroot:
    """Write the tiny dataroot (module docstring) under ``root``."""
    root = Path(root)
    frames = _keyframes()
    tables = _tables(frames, root)
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows, indent=1))
    images = {}
    for f in frames:
        path = root / "samples" / "CAM_FRONT" / f"{f['token']}__CAM_FRONT.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        shade = 40 + 20 * f["k"]
        Image.new("RGB", (32, 16), (shade, 90, 160)).save(path, format="JPEG")
        images[f["token"]] = path
    (root / "maps").mkdir(exist_ok=True)
    Image.new("L", (8, 8), 255).save(root / "maps" / "mask.png")
    return Dataroot(root, version, tuple(f["token"] for f in frames), images,
                    {f["token"]: expected_gt_boxes(frames, i) for i, f in enumerate(frames)})


def _tables(frames: list[dict[str, Any]], root: Path) -> dict[str, list[dict[str, Any]]]:
    cats = sorted({b["name"] for f in frames for b in f["boxes"]})
    tables: dict[str, list[dict[str, Any]]] = {
        "category": [{"token": f"cat-{c}", "name": c, "description": c} for c in cats],
        "attribute": [{"token": "attr-moving", "name": "vehicle.moving", "description": "moving"}],
        "visibility": [{"token": "4", "level": "v80-100", "description": "visible"}],
        "sensor": [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": "sensor-cam", "channel": "CAM_FRONT", "modality": "camera"}],
        "calibrated_sensor": [
            {"token": "cs-lidar", "sensor_token": "sensor-lidar", "translation": LIDAR_T.tolist(),
             "rotation": quat(LIDAR_YAW), "camera_intrinsic": []},
            {"token": "cs-cam", "sensor_token": "sensor-cam", "translation": [1.7, 0.0, 1.5],
             "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[20.0, 0, 16.0], [0, 20.0, 8.0], [0, 0, 1]]}],
        "log": [{"token": "log-0", "logfile": "tiny", "vehicle": "n008", "date_captured": "2020-01-01",
                 "location": "singapore-onenorth"}],
        "map": [{"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior",
                 "filename": "maps/mask.png"}],
        "scene": [], "sample": [], "sample_data": [], "ego_pose": [], "instance": [], "sample_annotation": []}
    for scene, n, _, _ in SCENES:
        toks = [f["token"] for f in frames if f["scene"] == scene]
        tables["scene"].append({"token": scene, "name": scene, "description": "tiny", "log_token": "log-0",
                                "nbr_samples": n, "first_sample_token": toks[0], "last_sample_token": toks[-1]})
    for i, f in enumerate(frames):
        prev = frames[i - 1]["token"] if f["k"] > 0 else ""
        nxt = frames[i + 1]["token"] if f["k"] + 1 < f["n"] else ""
        tables["sample"].append({"token": f["token"], "timestamp": f["ts"], "scene_token": f["scene"],
                                 "prev": prev, "next": nxt})
        tables["ego_pose"].append({"token": f"ep-{f['token']}", "timestamp": f["ts"],
                                   "translation": f["ego"].tolist(), "rotation": quat(f["yaw"])})
        for ch, cs, fmt, name in (("LIDAR_TOP", "cs-lidar", "pcd", f"samples/LIDAR_TOP/{f['token']}.pcd.bin"),
                                  ("CAM_FRONT", "cs-cam", "jpg", f"samples/CAM_FRONT/{f['token']}__CAM_FRONT.jpg")):
            tables["sample_data"].append({
                "token": f"sd-{ch}-{f['token']}", "sample_token": f["token"], "ego_pose_token": f"ep-{f['token']}",
                "calibrated_sensor_token": cs, "timestamp": f["ts"], "fileformat": fmt, "is_key_frame": True,
                "height": 16 if fmt == "jpg" else 0, "width": 32 if fmt == "jpg" else 0, "filename": name,
                "prev": f"sd-{ch}-{prev}" if prev else "", "next": f"sd-{ch}-{nxt}" if nxt else ""})
    _annotations(frames, tables)
    return tables


def _annotations(frames: list[dict[str, Any]], tables: dict[str, list[dict[str, Any]]]) -> None:
    by_inst: dict[str, list[str]] = {}
    cat_of = {}
    for f in frames:
        for b in f["boxes"]:
            tok = f"ann-{f['token']}-{b['instance']}"
            by_inst.setdefault(b["instance"], []).append(tok)
            cat_of[b["instance"]] = b["name"]
            tables["sample_annotation"].append({
                "token": tok, "sample_token": f["token"], "instance_token": b["instance"],
                "attribute_tokens": ["attr-moving"], "visibility_token": "4",
                "translation": [b["xy"][0], b["xy"][1], 1.0], "size": list(b["size"]), "rotation": quat(b["yaw"]),
                "num_lidar_pts": 10, "num_radar_pts": 0, "prev": "", "next": ""})
    index = {a["token"]: a for a in tables["sample_annotation"]}
    for inst, toks in by_inst.items():
        for a, b in zip(toks, toks[1:], strict=False):
            index[a]["next"], index[b]["prev"] = b, a
        tables["instance"].append({"token": inst, "category_token": f"cat-{cat_of[inst]}",
                                   "nbr_annotations": len(toks), "first_annotation_token": toks[0],
                                   "last_annotation_token": toks[-1]})
