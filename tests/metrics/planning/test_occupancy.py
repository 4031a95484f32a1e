"""Tests for rbencore_nav.metrics.planning.occupancy: hand-computed rasters, yaw, classes, 255 frames, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rbencore_nav.metrics.planning.occupancy import (
    BoxBEV,
    detection_class,
    occupancy_from_boxes,
    occupancy_from_boxes_batch,
)
from rbencore_nav.metrics.planning.scoring import evaluate_planning


def _cells(frame: np.ndarray) -> set[tuple[int, int]]:
    return set(map(tuple, np.argwhere(frame != 0).tolist()))


def _rect(rows: range, cols: range) -> set[tuple[int, int]]:
    return {(r, c) for r in rows for c in cols}


def _one_frame(box, **kw) -> np.ndarray:
    return occupancy_from_boxes([[box]] + [[]] * 5, **kw)[0]


def test_box_heading_forward_covers_hand_computed_cells():
    # 2 m wide x 4 m long at (0, 10), heading +y (yaw 90 deg): corners x = +-1, y = 8 / 12.
    # Vertices round((c + 50) / 0.5): cols 98 / 102, rows 116 / 124; the fill includes the boundary.
    frame = _one_frame(BoxBEV(0.0, 10.0, 2.0, 4.0, math.pi / 2, "car"))
    assert _cells(frame) == _rect(range(116, 125), range(98, 103))
    assert frame.dtype == np.uint8 and frame.max() == 1


def test_yaw_zero_puts_the_length_along_x():
    frame = _one_frame(BoxBEV(0.0, 10.0, 2.0, 4.0, 0.0, "vehicle.car"))
    assert _cells(frame) == _rect(range(118, 123), range(96, 105))  # x = -2..2, y = 9..11


def test_vertex_rounding_is_half_to_even():
    # x from 0.25 to 0.75 -> (x + 50) / 0.5 = 100.5 / 101.5 -> 100 / 102 (np.round semantics); y 10..12
    frame = _one_frame(BoxBEV(0.5, 11.0, 0.5, 2.0, math.pi / 2, "truck"))
    assert _cells(frame) == _rect(range(120, 125), range(100, 103))


def test_rotated_box_is_symmetric_and_centred():
    frame = _one_frame(BoxBEV(0.0, 0.0, 2.0, 2.0, math.pi / 4, "car"))  # a diamond at the origin
    cells = _cells(frame)
    assert (100, 100) in cells and (100, 98) in cells and (100, 102) in cells and (98, 100) in cells
    assert (98, 98) not in cells and (102, 102) not in cells
    assert cells == {(200 - r, 200 - c) for r, c in cells}  # point symmetric about vertex (100, 100)


def test_classes_follow_the_preset():
    ped = BoxBEV(0.0, 10.0, 1.0, 1.0, 0.0, "human.pedestrian.adult")
    assert _one_frame(ped).sum() == 0  # uniad: vehicles only
    assert _one_frame(ped, convention="stp3").sum() > 0  # stp3: vehicles + pedestrians
    assert _one_frame(BoxBEV(0.0, 10.0, 2.0, 4.0, 0.0, "vehicle.emergency.police")).sum() == 0
    assert _one_frame(BoxBEV(0.0, 10.0, 2.0, 4.0, 0.0, "barrier"), classes=["barrier"]).sum() > 0
    assert detection_class("vehicle.bus.rigid") == "bus"
    with pytest.raises(ValueError, match="unknown object class"):
        _one_frame(BoxBEV(0.0, 10.0, 2.0, 4.0, 0.0, "spaceship"))


def test_invalid_frames_are_255_and_boxes_are_clipped():
    boxes = [[(48.0, 0.0, 2.0, 6.0, 0.0, "car")], [], None, [], [], []]
    occ = occupancy_from_boxes(boxes, valid_frames=[True, True, True, True, False, False])
    assert occ.shape == (6, 200, 200)
    assert (occ[2] == 255).all() and (occ[4] == 255).all() and (occ[5] == 255).all()
    assert (occ[1] == 0).all()
    # x = 45..51 -> vertex cols 190 / 202 (filled up to the last column 199), y = -1..1 -> rows 98 / 102
    assert _cells(occ[0]) == _rect(range(98, 103), range(190, 200))


def test_box_input_forms_and_errors():
    as_dict = {"x": 0.0, "y": 10.0, "width": 2.0, "length": 4.0, "yaw": math.pi / 2, "category": "car"}
    a = _one_frame(as_dict)
    b = _one_frame((0.0, 10.0, 2.0, 4.0, math.pi / 2, "car"))
    np.testing.assert_array_equal(a, b)
    assert BoxBEV.from_dict(BoxBEV(**as_dict).to_dict()) == BoxBEV(**as_dict)
    with pytest.raises(ValueError, match="frames"):
        occupancy_from_boxes([[]] * 7)
    with pytest.raises(ValueError, match="frame 0 box 0"):
        _one_frame((0.0, float("nan"), 2.0, 4.0, 0.0, "car"))
    with pytest.raises(ValueError, match="> 0"):
        _one_frame((0.0, 1.0, -2.0, 4.0, 0.0, "car"))


def test_batch_helper_and_metric_round_trip():
    ahead = BoxBEV(0.0, 6.0, 2.0, 2.0, math.pi / 2, "car")  # rows 110..114, cols 98..102
    samples = [[[ahead]] * 6, [[]] * 6]
    valid = np.array([[True] * 6, [True] * 4 + [False] * 2])
    occ = occupancy_from_boxes_batch(samples, valid_frames=valid)
    assert occ.shape == (2, 6, 200, 200) and (occ[1, 4:] == 255).all() and (occ[1, :4] == 0).all()
    pred = np.array([[[0.0, 4.0]] * 6, [[0.0, 4.0]] * 6])
    gt = np.array([[[10.0, 4.0]] * 6, [[10.0, 4.0]] * 4 + [[0.0, 0.0]] * 2])
    res = evaluate_planning(pred, gt, valid.astype(float), occ)
    assert res.collision_counts.tolist() == [1] * 6  # sample 0 always; sample 1 masked by its 255 frames
    with pytest.raises(ValueError, match="sample 1"):
        occupancy_from_boxes_batch([[[]] * 6, [[]] * 7])
