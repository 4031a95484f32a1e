"""The front camera of a nuScenes sample: its calibration and the pinhole projection of planned trajectories.

nuScenes stores each sensor's calibration as a ``calibrated_sensor`` record (``v1.0-*/calibrated_sensor.json``,
reached from a sample through ``sample_data`` of the channel)::

    {"translation": [x, y, z],            # the sensor in the ego frame (m; x forward, y left, z up, ground z = 0)
     "rotation": [w, x, y, z],            # unit quaternion, sensor frame -> ego frame
     "camera_intrinsic": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}   # [] for a non-camera sensor

The camera frame is x right, y down, z forward (the optical axis). A planned trajectory (UniAD / Agent-Driver) is
in the current ``LIDAR_TOP`` frame, x right and y forward, on the ground. A waypoint ``(x, y)`` is taken to the ego
frame with the LiDAR's record and put on the ground (ego z = 0), then into the camera frame with the camera's
record, and projected with the intrinsic matrix: ``u = fx X / Z + cx``, ``v = fy Y / Z + cy``. A point less than
:data:`MIN_DEPTH_M` in front of the camera (behind it, or beside it) has no image position: it is dropped and
counted, never clamped. The two sensors' small timestamp difference (their ego poses) is ignored.

The bundled sample (:mod:`rbencore_nav.datasets.nuscenes.samples`) carries both records per sample in the
extension field ``calibrated_sensor`` = ``{"CAM_FRONT": {...}, "LIDAR_TOP": {...}}``, in exactly this layout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MIN_DEPTH_M = 0.1
"""Points nearer than this along the optical axis (or behind the camera) are not projected (m)."""
CHANNELS = ("CAM_FRONT", "LIDAR_TOP")

__all__ = ["CHANNELS", "MIN_DEPTH_M", "FrontCamera", "FrontViews", "Projection", "load_front_views",
           "quaternion_matrix"]


def quaternion_matrix(wxyz: Any, where: str = "rotation") -> np.ndarray:
    """The ``(3, 3)`` rotation matrix of a unit quaternion ``[w, x, y, z]`` (nuScenes order).

    Args:
        wxyz: Four finite numbers whose norm is 1 within 1e-3 (normalised before use).
        where: The field named in an error.

    Raises:
        ValueError: Not four finite numbers, or not a unit quaternion.
    """
    q = np.asarray(wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.isfinite(q).all():
        raise ValueError(f"{where}: expected a quaternion [w, x, y, z] of 4 finite numbers, got {wxyz!r}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{where}: not a unit quaternion (norm {n:.4f})")
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _vector(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{where}: expected {shape} finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class Projection:
    """Trajectory waypoints on the image.

    Attributes:
        uv: ``(N, 2)`` pixel positions (u right, v down); NaN for a dropped point.
        in_front: ``(N,)`` True where the point is at least :data:`MIN_DEPTH_M` in front of the camera.
        depth: ``(N,)`` distance along the optical axis (m).
    """

    uv: np.ndarray
    in_front: np.ndarray
    depth: np.ndarray

    @property
    def n_dropped(self) -> int:
        """Points behind (or too near) the camera, left out of the image."""
        return int((~self.in_front).sum())


@dataclass(frozen=True)
class FrontCamera:
    """A front camera and the LiDAR frame the trajectories are given in.

    Attributes:
        intrinsic: ``(3, 3)`` camera matrix (px).
        cam_rotation, cam_translation: Camera -> ego rotation ``(3, 3)`` and the camera's position ``(3,)`` (m).
        lidar_rotation, lidar_translation: LiDAR -> ego rotation and position.
    """

    intrinsic: np.ndarray
    cam_rotation: np.ndarray
    cam_translation: np.ndarray
    lidar_rotation: np.ndarray
    lidar_translation: np.ndarray

    @classmethod
    def from_calibrated_sensors(cls, sensors: Mapping[str, Any], where: str = "calibrated_sensor") -> FrontCamera:
        """Read ``{"CAM_FRONT": record, "LIDAR_TOP": record}`` of nuScenes ``calibrated_sensor`` records.

        Args:
            sensors: The two records (module docstring).
            where: The field named in an error (e.g. ``record 'abc': field 'calibrated_sensor'``).

        Raises:
            ValueError: A channel missing, a malformed translation / rotation / intrinsic, or a camera matrix
                that is not ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with positive focal lengths.
        """
        if not isinstance(sensors, Mapping) or any(not isinstance(sensors.get(c), Mapping) for c in CHANNELS):
            raise ValueError(f"{where}: expected an object with the records {', '.join(CHANNELS)}")
        cam, lidar = sensors["CAM_FRONT"], sensors["LIDAR_TOP"]
        k = _vector(cam.get("camera_intrinsic"), (3, 3), f"{where}.CAM_FRONT.camera_intrinsic")
        if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
            raise ValueError(f"{where}.CAM_FRONT.camera_intrinsic: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                             f"with fx, fy > 0, got {k.tolist()}")
        return cls(k, quaternion_matrix(cam.get("rotation"), f"{where}.CAM_FRONT.rotation"),
                   _vector(cam.get("translation"), (3,), f"{where}.CAM_FRONT.translation"),
                   quaternion_matrix(lidar.get("rotation"), f"{where}.LIDAR_TOP.rotation"),
                   _vector(lidar.get("translation"), (3,), f"{where}.LIDAR_TOP.translation"))

    def project(self, points: Any) -> Projection:
        """Project ground waypoints given in the LiDAR frame onto the image.

        Args:
            points: ``(N, 2)`` waypoints (m; x right, y forward: the planning frame).

        Returns:
            The :class:`Projection` (points behind the camera dropped, not clamped).
        """
        xy = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lidar = np.column_stack([xy, np.zeros(len(xy))])
        ego = lidar @ self.lidar_rotation.T + self.lidar_translation
        ego[:, 2] = 0.0  # on the ground
        cam = (ego - self.cam_translation) @ self.cam_rotation  # R^T (p - t), row vectors
        depth = cam[:, 2]
        in_front = depth >= MIN_DEPTH_M
        uv = np.full((len(xy), 2), np.nan)
        pix = cam[in_front] @ self.intrinsic.T
        uv[in_front] = pix[:, :2] / pix[:, 2:3]
        return Projection(uv, in_front, depth)


@dataclass(frozen=True)
class FrontViews:
    """The front image and camera of each token that has both, and why the others have none.

    Attributes:
        views: ``{token: (image path, FrontCamera)}``.
        missing: ``{token: reason}`` (``no record``, ``no calibrated_sensor``, ``no image``): drawn without a camera,
            counted.
    """

    views: Mapping[str, tuple[Path, FrontCamera]]
    missing: Mapping[str, str]


def load_front_views(annotations: str | Path, images_dir: str | Path, tokens: Sequence[str]) -> FrontViews:
    """The front views of ``tokens`` from an Agent-Driver ``data_samples_*.json`` whose records carry the
    ``calibrated_sensor`` extension, and the images ``<images_dir>/<token>.jpg``.

    Args:
        annotations: The annotation file.
        images_dir: Folder of the front images (a path leading outside it is refused).
        tokens: The tokens wanted.

    Raises:
        FileNotFoundError: ``images_dir`` is not a folder.
        ValueError: Unreadable annotations, or a record's ``calibrated_sensor`` malformed (names file, token, field).
    """
    from rbencore_nav.core.paths import contained_path
    from rbencore_nav.datasets.nuscenes.convert import load_annotations

    root = Path(images_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"images dir {root} does not exist")
    records = {str(r.get("token")): r for r in load_annotations(annotations)}
    views, missing = {}, {}
    for tok in tokens:
        rec = records.get(tok)
        if rec is None or rec.get("calibrated_sensor") is None:
            missing[tok] = "no record" if rec is None else "no calibrated_sensor"
            continue
        cam = FrontCamera.from_calibrated_sensors(rec["calibrated_sensor"],
                                                  f"{annotations}: record {tok!r}: field calibrated_sensor")
        path = contained_path(f"{tok}.jpg", root, where=f"record {tok!r}: field 'image'")
        if not path.is_file():
            missing[tok] = "no image"
            continue
        views[tok] = (path, cam)
    return FrontViews(views, missing)
