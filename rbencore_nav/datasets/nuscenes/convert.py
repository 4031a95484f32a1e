"""Adapter for the Mao-style nuScenes language annotations (Agent-Driver ``data_samples_{train,val}.json``).

Each record (keyed by a nuScenes keyframe ``sample`` token) becomes one driving :class:`Demonstration`
(the record layout of the Agent-Driver release; paper App. D "Autonomous Driving"):

* **context**: the ``ego`` block **without** its ``Mission Goal:`` line (current state, CAN bus, 2 s history),
  under the normalised header ``*****Ego States:*****``, plus the front camera image: ``<images_dir>/<token>.jpg``
  or, with ``dataroot``, the ``CAM_FRONT`` sample_data path from nuscenes-devkit. That source path must resolve
  (symlinks followed) inside ``images_dir`` / ``dataroot`` (a token such as ``../../x`` or a symlinked
  ``<token>.jpg`` pointing out is refused unless ``allow_external_paths``); the image is then placed in
  ``out_dir/images/`` (a hard link, or a copy across file systems) under the one-to-one name
  :func:`rbencore_nav.core.paths.safe_file_name` gives the token, and ``demos.jsonl`` records it relative to
  ``out_dir``, so the output folder holds everything its demonstrations read.
* **action**: the six waypoints of ``planning_target`` (``Planned Trajectory:\\n[(x,y), ...]``), read with
  bracket matching + ``ast.literal_eval``. When the record carries the numeric array ``ego_fut_traj`` (our
  extension, Agent-Driver pickle layout ``(7, 2)`` with the current point first, or ``(6, 2)``) the array is
  used and must agree with the text to 0.0051 m (the text is ``%.2f``-rounded).
* **primitives** (the paper's six): Mission Goal (``ego``'s ``Mission Goal:`` line), Perception (``perception``
  below its header), Notable Objects (``reasoning``'s Notable Objects / Potential Effects entries), Collidable
  Objects (the same entries of ``chain_of_thoughts``), Driving Plan (``chain_of_thoughts``' ``Driving Plan:`` or
  ``Meta Action:`` line), Experience (``experiences`` below its header; absent when None). Headers are matched
  leniently (``Ego States`` / ``Ego-States``, any number of ``*``); source text bugs ("CHANE LANE", "in 6s")
  are kept verbatim. A primitive whose source is missing or empty is absent and counted in the report.

**Our extension fields** (not in the released files; written by :mod:`rbencore_nav.datasets.nuscenes.samples`):

* ``ego_fut_traj``: ``(7, 2)`` future ego positions, index 0 = current (0, 0); metres, current LiDAR frame.
* ``ego_fut_mask``: ``(6,)`` or ``(6, 2)`` 0/1 validity of the future steps (default all 1).
* ``gt_boxes``: 7 frames (index 0 = current keyframe, 1..6 = the next keyframes at 0.5 .. 3.0 s); each frame is
  ``null`` when past the scene end, else a list of ``{"name", "x", "y", "w", "l", "yaw"}`` boxes: nuScenes
  category name (e.g. ``vehicle.car``), centre (m) in the **current** LiDAR frame (x right, y forward), width
  and length (m), yaw (rad, counter-clockwise from +x, the devkit's ``quaternion_yaw`` convention).
* ``calibrated_sensor``: ``{"CAM_FRONT": record, "LIDAR_TOP": record}``, nuScenes ``calibrated_sensor`` records
  (``translation``, ``rotation`` quaternion w-x-y-z, ``camera_intrinsic``) of the front camera and the LiDAR;
  ``rbencore-nav plot bev --annotations`` projects the trajectories onto the front image with them
  (:mod:`rbencore_nav.datasets.nuscenes.camera`). The converter does not read it.

When every converted record has ``gt_boxes`` (or ``dataroot`` is given), ``eval_bundle/`` holds the planning GT
(:func:`rbencore_nav.evaluation.gt_bundle.save_planning_bundle`): trajectories, masks, vehicle-only occupancy and the
vehicle + pedestrian (``stp3``) occupancy of future frames 1..6.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.numbers import real_array
from rbencore_nav.core.paths import contained_path, safe_file_name
from rbencore_nav.core.provenance import atomic_write_json, env_block
from rbencore_nav.core.records import Context, Demonstration, write_jsonl
from rbencore_nav.core.strict_json import DECODER, DuplicateKeyError, line_of_duplicate, load_json, read_text
from rbencore_nav.encore.parse import bracketed_list, points_from_literal
from rbencore_nav.metrics.planning.conventions import UNIAD

logger = logging.getLogger(__name__)

EGO_HEADER = "*****Ego States:*****"
HORIZON = UNIAD.horizon  # future waypoints / keyframes per record: the planning presets' horizon
PRIMITIVE_SOURCES: dict[str, str] = {
    "Mission Goal": "ego", "Perception": "perception", "Notable Objects": "reasoning",
    "Collidable Objects": "chain_of_thoughts", "Driving Plan": "chain_of_thoughts", "Experience": "experiences",
}
TEXT_FIELDS = ("ego", "perception", "commonsense", "experiences", "reasoning", "chain_of_thoughts",
               "planning_target")
ROUND_TOL = 0.0051  # %.2f rounding of the text vs the numeric array
DEVKIT_IMPORTS = "pyquaternion cachetools opencv-python-headless scikit-learn"  # what nuscenes-devkit 1.2.0 imports

_MISSION_RE = re.compile(r"^\s*-?\s*mission\s+goal\s*:\s*(.*?)\s*$", re.IGNORECASE)
_NOTABLE_RE = re.compile(r"^\s*-?\s*notable\s+objects\b", re.IGNORECASE)
_PLAN_RE = re.compile(r"^\s*-?\s*(?:driving\s+plan|meta\s+action)\s*:\s*(.*?)\s*$", re.IGNORECASE)
_STAR_HEADER_RE = re.compile(r"^\s*\*{2,}\s*(.*?)\s*:?\s*\*{2,}\s*$")


def _header_key(title: str) -> str:
    return re.sub(r"[^a-z]", "", title.lower())


def strip_header(text: str, title: str) -> str:
    """Drop a leading ``*****<title>:*****`` line (lenient: spaces/hyphens/case/star count) and outer newlines."""
    lines = text.strip("\n").split("\n")
    first = lines[0].strip() if lines else ""
    m = _STAR_HEADER_RE.match(first)
    if m and _header_key(m.group(1)) == _header_key(title):
        lines = lines[1:]
    elif _header_key(first.rstrip(":")) == _header_key(title) and first.endswith(":"):  # GPT-Driver "Ego-States:"
        lines = lines[1:]
    return "\n".join(line.rstrip() for line in lines).strip("\n")


@dataclass(frozen=True)
class EgoBlock:
    """The parsed ``ego`` field.

    Attributes:
        state_lines: Every line except the header and the mission goal (current state, CAN bus, history).
        mission_goal: The ``Mission Goal:`` value (``FORWARD`` / ``LEFT`` / ``RIGHT``), or None.
    """

    state_lines: tuple[str, ...]
    mission_goal: str | None

    def context_text(self) -> str:
        """The context text: normalised header + state lines (never the mission goal)."""
        return "\n".join((EGO_HEADER, *self.state_lines))


def parse_ego(text: str) -> EgoBlock:
    """Split the ``ego`` field into state lines and mission goal (every ``Mission Goal`` line is removed)."""
    goal = None
    keep = []
    for line in strip_header(text, "Ego States").split("\n"):
        m = _MISSION_RE.match(line)
        if m:
            goal = goal if goal is not None else (m.group(1) or None)
        elif line.strip():
            keep.append(line)
    return EgoBlock(tuple(keep), goal)


def thought_entries(text: str) -> str | None:
    """The Notable Objects / Potential Effects entries of a chain of thought, verbatim layout, or None.

    Lines from the first ``Notable Objects`` line up to the ``Driving Plan:`` / ``Meta Action:`` line (or the
    end); zero, one or many entries; the ``- Notable Objects: None`` layout is kept.
    """
    out: list[str] = []
    for line in text.split("\n"):
        if _PLAN_RE.match(line) or (out and _STAR_HEADER_RE.match(line)):
            break
        if out or _NOTABLE_RE.match(line):
            out.append(line.rstrip())
    body = "\n".join(out).strip("\n")
    return body or None


def driving_plan(text: str) -> str | None:
    """The value of the first ``Driving Plan:`` (or ``Meta Action:``) line, verbatim, or None."""
    for line in text.split("\n"):
        m = _PLAN_RE.match(line)
        if m and m.group(1):
            return m.group(1)
    return None


def extract_primitives(record: Mapping[str, Any]) -> tuple[dict[str, str], dict[str, str]]:
    """Map one record to the six primitives.

    Returns:
        ``(primitives {name: text}, absent {name: reason})``.
    """
    texts = {k: record.get(k) for k in PRIMITIVE_SOURCES.values()}

    def run(src: str, fn: Callable[[str], str | None]) -> str | None:
        return fn(texts[src]) if isinstance(texts[src], str) else None

    found: dict[str, str | None] = {
        "Mission Goal": run("ego", lambda t: parse_ego(t).mission_goal),
        "Perception": run("perception", lambda t: strip_header(t, "Perception Results") or None),
        "Notable Objects": run("reasoning", thought_entries),
        "Collidable Objects": run("chain_of_thoughts", thought_entries),
        "Driving Plan": run("chain_of_thoughts", driving_plan),
        "Experience": run("experiences", lambda t: strip_header(t, "Past Driving Experience for Reference") or None),
    }
    primitives, absent = {}, {}
    for name, value in found.items():
        src = PRIMITIVE_SOURCES[name]
        if value:
            primitives[name] = value
        elif texts[src] is None:
            absent[name] = f"field {src!r} missing or null"
        elif not isinstance(texts[src], str):
            absent[name] = f"field {src!r} is not text"
        else:
            absent[name] = f"not found in field {src!r}"
    return primitives, absent


def record_action(record: Mapping[str, Any], token: str) -> np.ndarray:
    """The ``(6, 2)`` planned trajectory of a record (numeric ``ego_fut_traj`` preferred, text checked)."""
    text = record.get("planning_target")
    from_text = None
    if text is not None:
        if not isinstance(text, str):
            raise ValueError(f"record {token!r}: field 'planning_target' is not text")
        try:
            from_text = points_from_literal(bracketed_list(text, "Planned Trajectory:"), HORIZON)
        except ValueError as exc:
            raise ValueError(f"record {token!r}: field 'planning_target': {exc}") from None
    if record.get("ego_fut_traj") is None:
        if from_text is None:
            raise ValueError(f"record {token!r}: field 'planning_target' is missing")
        return from_text
    try:
        arr = real_array(record["ego_fut_traj"])
    except ValueError as exc:
        raise ValueError(f"record {token!r}: field 'ego_fut_traj': {exc}") from None
    if arr.shape == (HORIZON + 1, 2):
        arr = arr[1:]
    if arr.shape != (HORIZON, 2) or not np.isfinite(arr).all():
        raise ValueError(f"record {token!r}: field 'ego_fut_traj' must be finite ({HORIZON + 1}, 2) or ({HORIZON}, 2), "
                         f"got {np.shape(record['ego_fut_traj'])}")
    if from_text is not None and np.abs(arr - from_text).max() > ROUND_TOL:
        raise ValueError(f"record {token!r}: field 'ego_fut_traj' disagrees with 'planning_target' by "
                         f"{np.abs(arr - from_text).max():.3f} m")
    return arr


def record_ego(record: Mapping[str, Any], token: str) -> str:
    """The ``ego`` text (the demonstration's context); missing, null, non-text or blank is an error."""
    if "ego" not in record:
        raise ValueError(f"record {token!r}: field 'ego' is missing (the context needs the ego state)")
    ego = record["ego"]
    if not isinstance(ego, str):
        raise ValueError(f"record {token!r}: field 'ego' must be text, got {'null' if ego is None else type(ego).__name__}")
    if not ego.strip():
        raise ValueError(f"record {token!r}: field 'ego' is empty (the context needs the ego state)")
    return ego


def record_mask(record: Mapping[str, Any], token: str) -> np.ndarray:
    """The ``(6, 2)`` uint8 GT mask (extension ``ego_fut_mask``; all ones when absent)."""
    if record.get("ego_fut_mask") is None:
        return np.ones((HORIZON, 2), dtype=np.uint8)
    try:
        m = real_array(record["ego_fut_mask"], allow_bool=True)
    except ValueError as exc:
        raise ValueError(f"record {token!r}: field 'ego_fut_mask': {exc}") from None
    if m.shape == (HORIZON,):
        m = np.repeat(m[:, None], 2, axis=1)
    if m.shape != (HORIZON, 2) or not np.isin(m, (0.0, 1.0)).all():
        raise ValueError(f"record {token!r}: field 'ego_fut_mask' must be 0/1 of shape ({HORIZON},) or ({HORIZON}, 2)")
    return m.astype(np.uint8)


# ------------------------------------------------------------------------------------------------ files


def load_annotations(path: str | Path) -> list[dict[str, Any]]:
    """Read a ``data_samples_*.json`` file: a JSON list, or concatenated (pretty-printed) JSON objects.

    The file must be UTF-8 without a BOM; a repeated key inside a record, invalid JSON or an empty list is a
    ``ValueError`` naming the file (and line).
    """
    p = Path(path)
    text = read_text(p, "JSON")
    try:
        obj = DECODER.decode(text)
    except ValueError:  # not one document: concatenated objects, or an error located by the reader below
        obj = _concatenated_objects(text, p)
    if isinstance(obj, dict):
        obj = [obj]
    if not isinstance(obj, list) or not all(isinstance(r, dict) for r in obj):
        raise ValueError(f"{p}: expected a JSON list of records or concatenated JSON objects")
    if not obj:
        raise ValueError(f"{p}: no records (empty annotation list)")
    return obj


def _concatenated_objects(text: str, p: Path) -> list[Any]:
    out, pos = [], 0
    while True:
        while pos < len(text) and text[pos] in " \t\r\n,":
            pos += 1
        if pos >= len(text):
            return out
        start = pos
        try:
            obj, pos = DECODER.raw_decode(text, pos)
        except DuplicateKeyError as exc:
            line = line_of_duplicate(text, exc.key, start) or text.count("\n", 0, start) + 1
            where = f"{p}:{line}" if text[start] == "[" else f"{p}:{line}: record {len(out)}"
            raise ValueError(f"{where}: duplicate key {exc.key!r} (keys must be unique)") from None
        except json.JSONDecodeError as exc:
            line = text.count("\n", 0, exc.pos) + 1
            raise ValueError(f"{p}:{line}: invalid JSON in record {len(out)} ({exc.msg})") from None
        out.append(obj)


def load_split(path: str | Path) -> dict[str, list[str]]:
    """Read ``split.json`` (``{"train": [tokens], "val": [tokens], ...}``)."""
    p = Path(path)
    obj = load_json(p)
    if not isinstance(obj, dict) or not all(isinstance(v, list) for v in obj.values()):
        raise ValueError(f"{p}: expected an object split name -> list of tokens")
    for name, tokens in obj.items():
        bad = [t for t in tokens if not isinstance(t, str) or not t]
        if bad:
            raise ValueError(f"{p}: split {name!r}: tokens must be non-empty strings, got {bad[0]!r}")
    return {k: list(v) for k, v in obj.items()}


# ------------------------------------------------------------------------------------------------ report


@dataclass(frozen=True)
class ConversionReport:
    """What :func:`convert_nuscenes` did.

    Attributes:
        n_records: Records in the annotation file.
        n_selected: Records kept by the split filter and ``limit``.
        n_converted: Demonstrations written.
        skipped: ``({"token", "field", "reason"}, ...)`` for invalid records (``skip_invalid=True``).
        primitives: ``{name: {"source", "present", "absent", "absent_reasons": {reason: n}, "absent_tokens"}}``.
        source_fields: ``{field: records carrying it (non-null)}`` over the selected records.
        images: ``{"source": "images_dir" | "dataroot" | "none", "found": n}``.
        eval_bundle: ``{"path", "n_tokens", "has_occ_stp3"}`` or ``{"path": None, "reason"}``.
        config: The call's arguments (paths as strings, seed, limit, split).
        outputs: Paths of ``demos.jsonl`` and ``report.json``.
        env: Provenance block.
    """

    n_records: int
    n_selected: int
    n_converted: int
    skipped: tuple[dict[str, str], ...]
    primitives: Mapping[str, Mapping[str, Any]]
    source_fields: Mapping[str, int]
    images: Mapping[str, Any]
    eval_bundle: Mapping[str, Any]
    config: Mapping[str, Any]
    outputs: Mapping[str, str] = field(default_factory=dict)
    env: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_skipped(self) -> int:
        """Number of records that could not be converted."""
        return len(self.skipped)

    def to_dict(self) -> dict[str, Any]:
        """The ``report.json`` content."""
        return {"n_records": self.n_records, "n_selected": self.n_selected, "n_converted": self.n_converted,
                "n_skipped": self.n_skipped, "skipped": [dict(s) for s in self.skipped],
                "primitives": {k: dict(v) for k, v in self.primitives.items()},
                "source_fields": dict(self.source_fields), "images": dict(self.images),
                "eval_bundle": dict(self.eval_bundle), "config": dict(self.config), "outputs": dict(self.outputs),
                "env": dict(self.env)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConversionReport:
        """Inverse of :meth:`to_dict`."""
        return cls(n_records=int(d["n_records"]), n_selected=int(d["n_selected"]),
                   n_converted=int(d["n_converted"]), skipped=tuple(dict(s) for s in d["skipped"]),
                   primitives={k: dict(v) for k, v in d["primitives"].items()},
                   source_fields=dict(d["source_fields"]), images=dict(d["images"]),
                   eval_bundle=dict(d["eval_bundle"]), config=dict(d["config"]), outputs=dict(d.get("outputs", {})),
                   env=dict(d.get("env", {})))


# ------------------------------------------------------------------------------------------------ images


def images_dir_lookup(images_dir: str | Path, allow_external: bool = False) -> Callable[[str], str]:
    """Token -> ``<images_dir>/<token>.jpg`` resolved; a path outside ``images_dir`` (unless ``allow_external``)
    or a missing file raises naming the token and field ``image``."""
    root = Path(images_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"images dir {root} does not exist")

    def lookup(token: str) -> str:
        path = contained_path(f"{token}.jpg", root, where=f"record {token!r}: field 'image'",
                              allow_external=allow_external)
        if not path.is_file():
            raise ValueError(f"record {token!r}: field 'image': {path} not found")
        return str(path)

    return lookup


def load_devkit(dataroot: str | Path, version: str) -> Any:
    """``nuscenes.NuScenes(version, dataroot)``; a clear ImportError when the optional extra is missing."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        raise ImportError(f"--dataroot needs nuscenes-devkit (optional extra 'nuscenes') and the modules it imports: "
                          f"pip install --no-deps nuscenes-devkit==1.2.0 && pip install {DEVKIT_IMPORTS} "
                          f"(import failed: {exc})") from exc
    return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def devkit_front_image(nusc: Any, token: str, allow_external: bool = False) -> str:
    """Absolute CAM_FRONT image path of ``token`` (``sample`` -> ``sample_data`` -> file), inside the dataroot
    unless ``allow_external``."""
    try:
        sample = nusc.get("sample", token)
    except KeyError:
        raise ValueError(f"record {token!r}: field 'image': token not in the nuScenes tables") from None
    path = nusc.get_sample_data_path(sample["data"]["CAM_FRONT"])
    return str(contained_path(path, nusc.dataroot, where=f"record {token!r}: field 'image' (sample_data filename)",
                              allow_external=allow_external))


def place_image(src: str | Path, out_dir: Path, token: str) -> str:
    """The image ``src`` as a path relative to ``out_dir``: as it is when it already lies inside ``out_dir``, else
    placed at ``out_dir/images/<safe_file_name(token)>.jpg`` (a hard link, or a copy when linking fails)."""
    src, out_r = Path(src).resolve(), out_dir.resolve()
    if out_r in src.parents:
        return str(src.relative_to(out_r))
    rel = f"images/{safe_file_name(token, src.suffix or '.jpg')}"
    dst = out_dir / rel
    if dst.is_file() and os.path.samefile(src, dst):
        return rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    return rel


def devkit_boxes(nusc: Any, token: str, n_future: int = HORIZON) -> list[list[dict[str, Any]] | None]:
    """The ``gt_boxes`` extension (module docstring) built from the devkit tables.

    Tested on a synthetic dataroot against boxes transformed independently (tests/datasets/nuscenes/test_devkit.py);
    never run on the real nuScenes tables here.

    Frames: the current keyframe and the next ``n_future`` ones via ``sample['next']`` (None past the scene end).
    Every annotation box comes from ``nusc.get_box`` in the **global** frame and is moved into the **current**
    keyframe's LiDAR frame: global -> ego_0 (inverse of the current LIDAR_TOP ``ego_pose``) -> lidar_0 (inverse
    of its ``calibrated_sensor``). This equals UniAD's per-frame lidar -> ego -> global -> ego_0 -> lidar_0
    chain. Yaw is ``quaternion_yaw`` of the box orientation in lidar_0 (rad, counter-clockwise from +x).
    """
    from nuscenes.eval.common.utils import quaternion_yaw
    from pyquaternion import Quaternion

    sample = nusc.get("sample", token)
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pose = nusc.get("ego_pose", lidar["ego_pose_token"])
    calib = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
    frames: list[list[dict[str, Any]] | None] = []
    cur: Mapping[str, Any] | None = sample
    for _ in range(n_future + 1):
        if cur is None:
            frames.append(None)
            continue
        objs = []
        for ann in cur["anns"]:
            box = nusc.get_box(ann)
            box.translate(-np.asarray(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.asarray(calib["translation"]))
            box.rotate(Quaternion(calib["rotation"]).inverse)
            objs.append({"name": box.name, "x": float(box.center[0]), "y": float(box.center[1]),
                         "w": float(box.wlh[0]), "l": float(box.wlh[1]), "yaw": float(quaternion_yaw(box.orientation))})
        frames.append(objs)
        cur = nusc.get("sample", cur["next"]) if cur["next"] else None
    return frames


# ------------------------------------------------------------------------------------------------ occupancy


def boxes_occupancy(frames: Sequence[Sequence[Mapping[str, Any]] | None], token: str, *,
                    include_current: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(occ, occ_stp3)`` from the ``gt_boxes`` extension, via :func:`rbencore_nav.metrics.planning.occupancy.occupancy_from_boxes`.

    Args:
        frames: The 7 frames (current + 6 future); a None frame (past the scene end) becomes all 255.
        token: For error messages.
        include_current: Return 7 frames (index 0 = current, the reference ``uniad_gt_seg`` layout) instead of
            the 6 future frames the metrics use.

    Returns:
        Two ``(6 | 7, 200, 200)`` uint8 arrays ``[step, row = y index, col = x index]``: the ``uniad`` class
        set (vehicles) and the ``stp3`` one (vehicles + pedestrians).
    """
    from rbencore_nav.metrics.planning.occupancy import occupancy_from_boxes

    tuples = check_boxes(frames, token)
    out = []
    for convention in ("uniad", "stp3"):
        try:
            future = occupancy_from_boxes(tuples[1:], valid_frames=[f is not None for f in tuples[1:]],
                                          convention=convention)
            if include_current:
                now = occupancy_from_boxes(tuples[:HORIZON], valid_frames=[f is not None for f in tuples[:HORIZON]],
                                           convention=convention)
                future = np.concatenate([now[:1], future])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"record {token!r}: field 'gt_boxes': {exc}") from None
        out.append(future)
    return out[0], out[1]


def check_boxes(frames: Any, token: str) -> list[list[tuple[float, float, float, float, float, str]] | None]:
    """The ``gt_boxes`` extension as box tuples per frame (None past the scene end); malformed is a ``ValueError``."""
    if isinstance(frames, (str, bytes)) or not isinstance(frames, Sequence) or len(frames) != HORIZON + 1:
        raise ValueError(f"record {token!r}: field 'gt_boxes' must hold {HORIZON + 1} frames (current + {HORIZON} future)")
    return [None if f is None else _box_tuples(f, token, i) for i, f in enumerate(frames)]


def _box_tuples(frame: Any, token: str, i: int) -> list[tuple[float, float, float, float, float, str]]:
    """Extension boxes ``{name, x, y, w, l, yaw}`` -> ``(x, y, width, length, yaw, category)`` tuples."""
    keys = ("x", "y", "w", "l", "yaw", "name")
    if isinstance(frame, (str, bytes)) or not isinstance(frame, Sequence) or not all(
            isinstance(b, Mapping) and set(keys) <= set(b) for b in frame):
        raise ValueError(f"record {token!r}: field 'gt_boxes' frame {i}: expected null or a list of boxes with "
                         f"{', '.join(keys)}")
    out = []
    for j, b in enumerate(frame):
        try:
            geom = real_array([b[k] for k in keys[:5]])
        except ValueError as exc:
            raise ValueError(f"record {token!r}: field 'gt_boxes' frame {i} box {j}: {exc}") from None
        if not np.isfinite(geom).all() or not isinstance(b["name"], str):
            raise ValueError(f"record {token!r}: field 'gt_boxes' frame {i} box {j}: geometry must be finite and "
                             f"'name' a string")
        out.append((*(float(v) for v in geom), b["name"]))
    return out


# ------------------------------------------------------------------------------------------------ conversion


def _fail(skip_invalid: bool, skipped: list[dict[str, str]], token: str, fld: str, reason: str) -> None:
    if not skip_invalid:
        raise ValueError(reason)
    logger.warning("skipping %s", reason)
    skipped.append({"token": token, "field": fld, "reason": reason})


def _field_of(message: str) -> str:
    m = re.search(r"field '([^']+)'", message)
    return m.group(1) if m else "?"


def _tokens(records: Sequence[Any], src: str, skip_invalid: bool, skipped: list[dict[str, str]]
            ) -> list[tuple[str, Mapping[str, Any]]]:
    """``(token, record)`` pairs; records without a token or with a repeated token are invalid."""
    out, seen = [], set()
    for i, rec in enumerate(records):
        token = rec.get("token")
        if not isinstance(token, str) or not token:
            _fail(skip_invalid, skipped, f"<record {i}>", "token", f"{src}: record {i}: field 'token' missing")
        elif token in seen:
            _fail(skip_invalid, skipped, token, "token", f"{src}: record {i}: field 'token' {token!r} repeated")
        else:
            seen.add(token)
            out.append((token, rec))
    return out


def _select(items: list[tuple[str, Mapping[str, Any]]], split_tokens: set[str] | None, limit: int | None,
            seed: int) -> list[tuple[str, Mapping[str, Any]]]:
    if split_tokens is not None:
        items = [it for it in items if it[0] in split_tokens]
    if limit is not None and limit < len(items):
        if limit < 0:
            raise ValueError(f"limit must be >= 0, got {limit}")
        keep = np.sort(np.random.default_rng(seed).choice(len(items), size=limit, replace=False))
        items = [items[i] for i in keep]
    return items


def _convert_one(token: str, record: Mapping[str, Any], image_fn: Callable[[str], str] | None,
                 out_dir: Path, meta: Mapping[str, Any]) -> tuple[Demonstration, dict[str, str]]:
    action = record_action(record, token)
    record_mask(record, token)  # the extension fields are checked per record, bundle or not
    if record.get("gt_boxes") is not None:
        check_boxes(record["gt_boxes"], token)
    primitives, absent = extract_primitives(record)
    text = parse_ego(record_ego(record, token)).context_text()
    images: tuple[str, ...] = ()
    if image_fn is not None:
        images = (place_image(image_fn(token), out_dir, token),)
    fields = sorted(k for k in TEXT_FIELDS if record.get(k) is not None)
    demo = Demonstration(id=token, domain="driving", context=Context(images=images, text=text), action=action,
                         primitives=primitives, meta={**meta, "fields": fields})
    return demo, absent


def _primitive_stats(absents: Mapping[str, Mapping[str, str]], n: int) -> dict[str, dict[str, Any]]:
    stats: dict[str, dict[str, Any]] = {}
    for name, src in PRIMITIVE_SOURCES.items():
        tokens = [t for t, a in absents.items() if name in a]
        reasons: dict[str, int] = {}
        for t in tokens:
            reasons[absents[t][name]] = reasons.get(absents[t][name], 0) + 1
        stats[name] = {"source": src, "present": n - len(tokens), "absent": len(tokens),
                       "absent_reasons": reasons, "absent_tokens": tokens}
    return stats


def _eval_bundle(items: Sequence[tuple[Demonstration, Mapping[str, Any]]], path: Path, nusc: Any,
                 meta: Mapping[str, Any]) -> dict[str, Any]:
    frames = [rec.get("gt_boxes") if nusc is None else devkit_boxes(nusc, d.id) for d, rec in items]
    lacking = [d.id for (d, _), f in zip(items, frames, strict=True) if f is None]
    if not items or lacking:
        reason = "no records" if not items else (f"{len(lacking)} of {len(items)} records have no 'gt_boxes' "
                                                 f"(first: {lacking[:3]}) and no dataroot was given")
        logger.warning("eval bundle not written: %s", reason)
        return {"path": None, "reason": reason}
    occs = [boxes_occupancy(f, d.id) for (d, _), f in zip(items, frames, strict=True)]
    save_planning_bundle = _import_save_bundle()
    save_planning_bundle(path, [d.id for d, _ in items], np.stack([d.action for d, _ in items]),
                         np.stack([record_mask(r, d.id) for d, r in items]), np.stack([o[0] for o in occs]),
                         occ_stp3=np.stack([o[1] for o in occs]), meta=dict(meta))
    return {"path": str(path), "n_tokens": len(items), "has_occ_stp3": True}


def _import_save_bundle() -> Callable[..., Any]:
    from rbencore_nav.evaluation.gt_bundle import save_planning_bundle

    return save_planning_bundle


def _split_tokens(split_file: str | Path | None, split: str | None) -> set[str] | None:
    if split_file is None:
        return None
    splits = load_split(split_file)
    if split not in splits:
        raise KeyError(f"{split_file}: no split {split!r}; valid: {', '.join(splits)}")
    return set(splits[split])


def _image_source(images_dir: str | Path | None, nusc: Any, allow_external: bool) -> Callable[[str], str] | None:
    if images_dir is not None:
        return images_dir_lookup(images_dir, allow_external)
    if nusc is not None:
        return lambda token: devkit_front_image(nusc, token, allow_external)
    logger.warning("no images_dir or dataroot: demonstrations have no front image")
    return None


def convert_nuscenes(annotations: str | Path, split_file: str | Path | None = None, split: str | None = "val",
                     images_dir: str | Path | None = None, dataroot: str | Path | None = None,
                     out_dir: str | Path | None = None, skip_invalid: bool = False, limit: int | None = None,
                     seed: int = 0, version: str = "v1.0-trainval", allow_external_paths: bool = False
                     ) -> ConversionReport:
    """Convert a ``data_samples_*.json`` file into ``demos.jsonl``, ``report.json`` and ``eval_bundle/``.

    Args:
        annotations: The annotation file (JSON list or concatenated objects).
        split_file: Optional ``split.json``; when given only tokens of ``split`` are kept.
        split: Split name inside ``split_file`` (recorded in each demo's meta).
        images_dir: Folder with ``<token>.jpg`` front images (exclusive with ``dataroot``).
        dataroot: nuScenes dataroot (front images and occupancy through nuscenes-devkit).
        out_dir: Output folder (required).
        skip_invalid: Count and skip malformed records instead of raising ``ValueError``.
        limit: Keep a seeded random subset of this many records (input order preserved).
        seed: Seed of that subset.
        version: nuScenes version for ``dataroot``.
        allow_external_paths: Accept front-image paths that resolve outside ``images_dir`` / ``dataroot``.

    Returns:
        The :class:`ConversionReport` (also written to ``out_dir/report.json``).
    """
    if out_dir is None:
        raise ValueError("out_dir is required")
    if images_dir is not None and dataroot is not None:
        raise ValueError("give images_dir or dataroot, not both")
    out, src = Path(out_dir), str(annotations)
    config = {"annotations": src, "split_file": None if split_file is None else str(split_file), "split": split,
              "images_dir": None if images_dir is None else str(images_dir),
              "dataroot": None if dataroot is None else str(dataroot), "version": version,
              "skip_invalid": skip_invalid, "limit": limit, "seed": seed, "allow_external_paths": allow_external_paths}
    records = load_annotations(annotations)
    split_tokens = _split_tokens(split_file, split)
    skipped: list[dict[str, str]] = []
    items = _select(_tokens(records, src, skip_invalid, skipped), split_tokens, limit, seed)
    if not items and split_tokens is not None:
        raise ValueError(f"{src}: no record belongs to split {split!r} of {split_file} ({len(records)} records)")
    nusc = load_devkit(dataroot, version) if dataroot is not None else None
    image_fn = _image_source(images_dir, nusc, allow_external_paths)
    meta = {"source": Path(src).name, "split": split}
    done, absents = [], {}
    for token, rec in items:
        try:
            demo, absent = _convert_one(token, rec, image_fn, out, meta)
        except ValueError as exc:
            _fail(skip_invalid, skipped, token, _field_of(str(exc)), f"{src}: {exc}")
            continue
        done.append((demo, rec))
        absents[token] = absent
    bundle = _eval_bundle(done, out / "eval_bundle", nusc, {"source": f"convert_nuscenes:{Path(src).name}",
                                                            "split": split, "seed": seed})
    report = ConversionReport(
        n_records=len(records), n_selected=len(items), n_converted=len(done), skipped=tuple(skipped),
        primitives=_primitive_stats(absents, len(done)),
        source_fields={k: sum(1 for _, r in items if r.get(k) is not None) for k in (*TEXT_FIELDS, "gt_boxes")},
        images={"source": "images_dir" if images_dir else "dataroot" if dataroot else "none",
                "found": sum(1 for d, _ in done if d.context.images)},
        eval_bundle=bundle, config=config,
        outputs={"demos": str(out / "demos.jsonl"), "report": str(out / "report.json")}, env=env_block(config))
    write_jsonl(out / "demos.jsonl", [d for d, _ in done])
    atomic_write_json(out / "report.json", report.to_dict())
    return report
