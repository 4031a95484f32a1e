"""GT occupancy for the planning metrics: rasterise future boxes the way UniAD's ``GenerateOccFlowLabels`` does.

Frame and conventions:

* Boxes are given per future frame (steps 1..6), **already re-framed into the current LiDAR frame**
  (x right, y forward, metres).
* ``yaw`` is the heading in radians measured **counter-clockwise from +x** in that frame, so a car driving
  straight ahead (+y) has ``yaw = pi/2``. ``length`` is the size along the heading, ``width`` across it.
* Vertex rule (reference): each bottom corner ``c`` maps to the integer vertex ``round((c - bx + dx/2) / dx)``
  = ``round((c + 50) / 0.5)``, rounding half to even like ``np.round``; the polygon on those integer vertices
  is filled with ``skimage.draw.polygon`` (boundary cells of axis-aligned edges are included, as with the
  reference's ``cv2.fillPoly``; on slanted edges the two fills can differ by a boundary cell).
* Output ``[row = y index, col = x index]``, 1 = occupied, 0 = free, 255 = frame past the scene end.
* Classes: nuScenes category names (``vehicle.car``) and detection class names (``car``) are both accepted;
  the kept set comes from the preset (``uniad``: 7 vehicle classes; ``stp3``: vehicles + pedestrians).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rbencore_nav.metrics.planning.conventions import PlanningPreset, get_planning_preset

DETECTION_CLASSES: tuple[str, ...] = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier",
                                      "motorcycle", "bicycle", "pedestrian", "traffic_cone")

#: nuScenes category -> detection class (None: a known category that is not one of the 10 detection classes).
NUSCENES_CATEGORY_TO_CLASS: dict[str, str | None] = {
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer",
    "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "movable_object.barrier": "barrier", "movable_object.trafficcone": "traffic_cone",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.wheelchair": None, "human.pedestrian.stroller": None, "human.pedestrian.personal_mobility": None,
    "vehicle.emergency.ambulance": None, "vehicle.emergency.police": None, "animal": None,
    "movable_object.debris": None, "movable_object.pushable_pullable": None, "static_object.bicycle_rack": None,
}


def detection_class(name: str) -> str | None:
    """Map a nuScenes category or detection class name to a detection class (None if it has none).

    Raises:
        ValueError: the name is neither a nuScenes category nor a detection class.
    """
    if name in DETECTION_CLASSES:
        return name
    if name in NUSCENES_CATEGORY_TO_CLASS:
        return NUSCENES_CATEGORY_TO_CLASS[name]
    raise ValueError(f"unknown object class {name!r}; expected a nuScenes category (e.g. 'vehicle.car') or one "
                     f"of {DETECTION_CLASSES}")


@dataclass(frozen=True)
class BoxBEV:
    """One object box in the current LiDAR frame.

    Attributes:
        x: Centre, m, lateral (right positive).
        y: Centre, m, forward.
        width: Size across the heading, m (> 0).
        length: Size along the heading, m (> 0).
        yaw: Heading, rad, counter-clockwise from +x.
        category: nuScenes category or detection class name.
    """

    x: float
    y: float
    width: float
    length: float
    yaw: float
    category: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BoxBEV:
        """Inverse of :meth:`to_dict` (extra keys are ignored)."""
        return cls(**{k: data[k] for k in ("x", "y", "width", "length", "yaw", "category")})

    def corners(self) -> np.ndarray:
        """``(4, 2)`` bottom corners ``(x, y)`` in polygon order (rear-right, front-right, front-left, rear-left)."""
        hx, hy = math.cos(self.yaw), math.sin(self.yaw)  # heading
        nx, ny = -hy, hx  # left normal
        signs = ((-1, -1), (1, -1), (1, 1), (-1, 1))  # (along, across)
        return np.array([[self.x + a * self.length / 2 * hx + s * self.width / 2 * nx,
                          self.y + a * self.length / 2 * hy + s * self.width / 2 * ny] for a, s in signs])


def _as_box(item: Any, where: str) -> BoxBEV:
    if isinstance(item, BoxBEV):
        box = item
    elif isinstance(item, Mapping):
        try:
            box = BoxBEV.from_dict(item)
        except KeyError as exc:
            raise ValueError(f"{where}: box mapping lacks field {exc.args[0]!r}") from None
    elif isinstance(item, Sequence) and len(item) == 6:
        box = BoxBEV(*item)
    else:
        raise TypeError(f"{where}: expected BoxBEV, a mapping or (x, y, width, length, yaw, category), got {item!r}")
    nums = (box.x, box.y, box.width, box.length, box.yaw)
    if not all(isinstance(v, (int, float, np.number)) and math.isfinite(v) for v in nums):
        raise ValueError(f"{where}: non-finite or non-numeric geometry {nums}")
    if box.width <= 0 or box.length <= 0:
        raise ValueError(f"{where}: width and length must be > 0, got {box.width}, {box.length}")
    return box


def rasterise_frame(boxes: Sequence[Any], classes: Sequence[str], preset: PlanningPreset,
                    where: str = "frame") -> np.ndarray:
    """Fill the boxes whose class is in ``classes`` into one ``(H, W)`` uint8 frame (1 = occupied)."""
    from skimage.draw import polygon

    size, dx = preset.grid_size, preset.grid_resolution
    origin = preset.first_cell_centre - dx / 2.0  # bx - dx/2 = grid_lower
    keep = {detection_class(c) for c in classes}
    frame = np.zeros((size, size), dtype=np.uint8)
    for k, item in enumerate(boxes):
        box = _as_box(item, f"{where} box {k}")
        if detection_class(box.category) not in keep:
            continue
        vertex = np.rint((box.corners() - origin) / dx).astype(np.int64)  # (4, [col = x, row = y])
        rr, cc = polygon(vertex[:, 1], vertex[:, 0], shape=(size, size))
        frame[rr, cc] = 1
    return frame


def occupancy_from_boxes(boxes_per_frame: Sequence[Sequence[Any] | None], *,
                         valid_frames: Sequence[bool] | np.ndarray | None = None,
                         classes: Sequence[str] | None = None,
                         convention: str | PlanningPreset = "uniad") -> np.ndarray:
    """GT occupancy of one sample from the boxes of its future frames.

    Args:
        boxes_per_frame: ``T`` (= preset horizon, 6) frames, each a sequence of boxes (:class:`BoxBEV`,
            mappings with its fields, or ``(x, y, width, length, yaw, category)`` tuples) in the current
            LiDAR frame; ``None`` marks a frame past the scene end.
        valid_frames: Optional ``(T,)`` bools; False frames are filled with the ignore value (255).
        classes: Class names to keep (default: ``preset.occupancy_classes``).
        convention: Preset supplying grid and classes.

    Returns:
        ``(T, H, W)`` uint8, ``[row = y index, col = x index]``.
    """
    preset = get_planning_preset(convention)
    frames = list(boxes_per_frame)
    if len(frames) != preset.horizon:
        hint = "; drop the current frame (frames[1:])" if len(frames) == preset.horizon + 1 else ""
        raise ValueError(f"boxes_per_frame: expected {preset.horizon} future frames, got {len(frames)}{hint}")
    valid = np.ones(preset.horizon, dtype=bool) if valid_frames is None else np.asarray(valid_frames, dtype=bool)
    if valid.shape != (preset.horizon,):
        raise ValueError(f"valid_frames: expected shape ({preset.horizon},), got {valid.shape}")
    kept = tuple(classes) if classes is not None else preset.occupancy_classes
    out = np.full((preset.horizon, preset.grid_size, preset.grid_size), preset.ignore_value, dtype=np.uint8)
    for t, boxes in enumerate(frames):
        if valid[t] and boxes is not None:
            out[t] = rasterise_frame(boxes, kept, preset, where=f"frame {t}")
    return out


def occupancy_from_boxes_batch(samples: Sequence[Sequence[Sequence[Any] | None]], *,
                               valid_frames: np.ndarray | None = None, classes: Sequence[str] | None = None,
                               convention: str | PlanningPreset = "uniad") -> np.ndarray:
    """:func:`occupancy_from_boxes` for N samples; ``valid_frames`` is ``(N, T)`` or None -> ``(N, T, H, W)``."""
    preset = get_planning_preset(convention)
    valid = None if valid_frames is None else np.asarray(valid_frames, dtype=bool)
    if valid is not None and valid.shape != (len(samples), preset.horizon):
        raise ValueError(f"valid_frames: expected shape ({len(samples)}, {preset.horizon}), got {valid.shape}")
    out = np.empty((len(samples), preset.horizon, preset.grid_size, preset.grid_size), dtype=np.uint8)
    for i, frames in enumerate(samples):
        try:
            out[i] = occupancy_from_boxes(frames, valid_frames=None if valid is None else valid[i],
                                          classes=classes, convention=preset)
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"sample {i}: {exc}") from exc
    return out
