"""The front camera: nuScenes calibrated_sensor records read strictly, pinhole projection checked by hand."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.datasets.nuscenes.camera import FrontCamera, load_front_views, quaternion_matrix
from rbencore_nav.datasets.nuscenes.samples import calibrated_sensors

SAMPLE = Path(__file__).resolve().parents[3] / "rbencore_nav" / "data" / "samples" / "nuscenes"


def test_quaternions_of_the_nuscenes_frames() -> None:
    # camera (x right, y down, z forward) -> ego (x forward, y left, z up): z -> x, x -> -y, y -> -z
    assert np.allclose(quaternion_matrix([0.5, -0.5, 0.5, -0.5]), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    r = 0.5 ** 0.5  # LiDAR (x right, y forward) -> ego: a -90 degree yaw, x -> -y, y -> x
    assert np.allclose(quaternion_matrix([r, 0, 0, -r]), [[0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match="rotation: not a unit quaternion"):
        quaternion_matrix([1.0, 1.0, 0.0, 0.0])


def test_sample_camera_projects_by_hand() -> None:
    """The sample's camera: f = 32 px, principal point (32, 14.4), 1.5 m above the ground below the LiDAR."""
    cam = FrontCamera.from_calibrated_sensors(calibrated_sensors())
    p = cam.project([[0.0, 10.0], [2.0, 10.0], [-1.0, 4.0], [0.0, -5.0], [0.0, 0.0]])
    # ground point straight ahead at 10 m: u = cx, v = cy + f * 1.5 / 10 = 14.4 + 4.8
    assert p.uv[0] == pytest.approx([32.0, 19.2])
    assert p.uv[1] == pytest.approx([32.0 + 32 * 2 / 10, 19.2])  # 2 m to the right: + f * 2 / 10
    assert p.uv[2] == pytest.approx([32.0 - 32 * 1 / 4, 14.4 + 32 * 1.5 / 4])
    assert p.depth[:3] == pytest.approx([10.0, 10.0, 4.0])
    # behind the camera and at the camera itself: dropped, counted, never clamped onto the image
    assert list(p.in_front) == [True, True, True, False, False] and p.n_dropped == 2
    assert np.isnan(p.uv[3:]).all()


def test_a_point_at_camera_height_projects_to_the_principal_point() -> None:
    sensors = calibrated_sensors()
    sensors["CAM_FRONT"]["translation"][2] = 0.0  # the optical axis on the ground plane
    cam = FrontCamera.from_calibrated_sensors(sensors)
    assert cam.project([[0.0, 10.0]]).uv[0] == pytest.approx([32.0, 14.4])


def test_a_camera_ahead_of_the_lidar() -> None:
    """nuScenes-like geometry: the camera 0.76 m ahead of the LiDAR, f = 1266 px, principal point (816, 492)."""
    r = 0.5 ** 0.5
    sensors = {"CAM_FRONT": {"translation": [1.70, 0.0, 1.51], "rotation": [0.5, -0.5, 0.5, -0.5],
                             "camera_intrinsic": [[1266.0, 0, 816.0], [0, 1266.0, 492.0], [0, 0, 1]]},
               "LIDAR_TOP": {"translation": [0.94, 0.0, 1.84], "rotation": [r, 0, 0, -r], "camera_intrinsic": []}}
    p = FrontCamera.from_calibrated_sensors(sensors).project([[1.0, 10.76], [0.0, 0.5]])
    # 10.76 m ahead of the LiDAR = 10 m ahead of the camera; 1 m right; the ground 1.51 m below the camera
    assert p.uv[0] == pytest.approx([816.0 + 1266.0 * 1.0 / 10.0, 492.0 + 1266.0 * 1.51 / 10.0])
    assert p.depth[1] == pytest.approx(0.5 - 0.76) and p.n_dropped == 1  # between the LiDAR and the camera


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s.pop("LIDAR_TOP"), "expected an object with the records CAM_FRONT, LIDAR_TOP"),
    (lambda s: s["CAM_FRONT"].update(camera_intrinsic=[]), r"CAM_FRONT.camera_intrinsic: expected \(3, 3\)"),
    (lambda s: s["CAM_FRONT"]["camera_intrinsic"][2].__setitem__(2, 0.0), "fx, fy > 0"),
    (lambda s: s["CAM_FRONT"].update(rotation=[1, 0, 0]), "CAM_FRONT.rotation: expected a quaternion"),
    (lambda s: s["LIDAR_TOP"].update(translation=[0, "a", 1]), r"LIDAR_TOP.translation: expected \(3,\)"),
])
def test_malformed_calibration_names_the_field(edit, message) -> None:  # noqa: ANN001
    sensors = copy.deepcopy(calibrated_sensors())
    edit(sensors)
    with pytest.raises(ValueError, match=f"record 'abc': field calibrated_sensor.*{message}"):
        FrontCamera.from_calibrated_sensors(sensors, "record 'abc': field calibrated_sensor")


def test_the_shipped_sample_carries_the_calibration_and_images(tmp_path: Path) -> None:
    records = json.loads((SAMPLE / "data_samples_val.json").read_text())
    assert all(r["calibrated_sensor"] == calibrated_sensors() for r in records)  # the generator's, as shipped
    tokens = [r["token"] for r in records[:3]]
    views = load_front_views(SAMPLE / "data_samples_val.json", SAMPLE / "images", [*tokens, "unknown"])
    assert list(views.views) == tokens and views.missing == {"unknown": "no record"}
    # without the image or the field: counted, not an error
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / f"{tokens[0]}.jpg").write_bytes((SAMPLE / "images" / f"{tokens[0]}.jpg").read_bytes())
    del records[2]["calibrated_sensor"]
    (tmp_path / "a.json").write_text(json.dumps(records))
    views = load_front_views(tmp_path / "a.json", tmp_path / "images", tokens)
    assert list(views.views) == tokens[:1]
    assert views.missing == {tokens[1]: "no image", tokens[2]: "no calibrated_sensor"}
