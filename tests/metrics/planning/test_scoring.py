"""Tests for rbencore_nav.metrics.planning.scoring: hand-computed grid cases, conventions, validation, parity."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbencore_nav.metrics.planning.conventions import PlanningPreset, get_planning_preset
from rbencore_nav.metrics.planning.reference import reference_planning, reference_table_uniad
from rbencore_nav.metrics.planning.scoring import (
    PlanningPerSample,
    PlanningResult,
    ego_footprint_cells,
    evaluate_planning,
    footprint_hits,
    summarise,
)
from rbencore_nav.metrics.registry import get_metric


def _empty(n: int = 1) -> np.ndarray:
    return np.zeros((n, 6, 200, 200), dtype=np.uint8)


def _straight(ys, x: float = 0.0) -> np.ndarray:
    return np.stack([np.full(6, x), np.asarray(ys, dtype=float)], axis=-1)[None]


def _ones(n: int = 1) -> np.ndarray:
    return np.ones((n, 6, 2))


# ------------------------------------------------------------------------------------------- hand-computed
def test_footprint_cells_at_origin():
    cells = ego_footprint_cells("uniad")
    assert cells.shape == (32, 2)
    expected = {(r, c) for r in range(97, 105) for c in range(98, 102)}
    assert set(map(tuple, cells.tolist())) == expected


def test_identical_trajectories_give_zero_l2_and_zero_collision():
    rng = np.random.default_rng(1)
    gt = np.cumsum(rng.normal([0, 3], 1.0, (20, 6, 2)), axis=1)
    occ = (rng.random((20, 6, 200, 200)) < 0.05).astype(np.uint8)
    res = evaluate_planning(gt, gt.copy(), _ones(20), occ, per_sample=True)
    assert all(v == 0.0 for v in res.l2.values())
    assert all(v == 0.0 for v in res.collision.values())
    assert res.collision_counts.tolist() == [0] * 6
    assert res.per_sample.gt_collision.any()  # the GT does touch boxes: masking is what makes this 0


def test_empty_grid_gives_zero_collision():
    pred = _straight([1, 2, 3, 4, 5, 6])
    res = evaluate_planning(pred, pred + 1.0, _ones(), _empty())
    assert res.collision_counts.tolist() == [0] * 6
    assert res.n_gt_collision == 0
    np.testing.assert_allclose(res.l2_per_step_float64, np.full(6, np.sqrt(2.0)))


def test_box_directly_ahead_hit_on_grid_cells():
    # Box cells rows 110..113 (y in [5, 7) m), cols 96..103 (x in [-2, 2) m) in every frame.
    occ = _empty()
    occ[0, :, 110:114, 96:104] = 1
    # Footprint rows at waypoint y: trunc(2y + 97) .. trunc(2y + 104); hit iff they reach 110..113.
    # y=1 -> 99..106, y=2.9 -> 102..109 (miss by one row), y=3 -> 103..110 (hit), y=5 hit, y=8 -> 113..120 hit,
    # y=8.5 -> 114..121 miss. The GT drives 10 m to the right (cols 118..121) and never hits.
    pred = _straight([1.0, 2.9, 3.0, 5.0, 8.0, 8.5])
    gt = _straight([1.0, 2.9, 3.0, 5.0, 8.0, 8.5], x=10.0)
    res = evaluate_planning(pred, gt, _ones(), occ, per_sample=True)
    assert res.collision_counts.tolist() == [0, 0, 1, 1, 1, 0]
    assert res.collision == pytest.approx({"1s": 0.0, "2s": 100.0, "3s": 0.0, "avg": 100.0 / 3}, rel=1e-6)
    # centre-point rule: rows trunc((y + 49.75) / 0.5): y=5 -> 109 (free), y=8 -> 115 (free) -> all 0
    assert res.per_sample.point_collision.tolist() == [[0, 0, 0, 0, 0, 0]]


def test_lateral_quantisation_hits_where_continuous_geometry_does_not():
    occ = _empty()
    occ[0, :, 110:114, 96:104] = 1  # x in [-2, 2)
    # cols trunc(2x + 98) .. trunc(2x + 101): x = 2.99 -> 103..106 touches col 103; x = 3.0 -> 104..107 misses.
    # Continuously the ego (half width 0.925 m) at x = 2.99 spans [2.065, 3.915] and misses the box.
    hit = footprint_hits(np.array([[[2.99, 5.0]] * 6, [[3.0, 5.0]] * 6]), np.repeat(occ, 2, axis=0))
    assert hit[:, 0].tolist() == [True, False]


def test_box_hit_by_gt_and_pred_counts_zero():
    occ = _empty()
    occ[0, :, 110:114, 96:104] = 1
    pred = _straight([5.0] * 6)
    gt = _straight([5.0] * 6, x=0.5)
    res = evaluate_planning(pred, gt, _ones(), occ, per_sample=True)
    assert res.per_sample.pred_hit.all() and res.per_sample.gt_collision.all()
    assert res.collision_counts.tolist() == [0] * 6
    assert res.per_sample.point_collision.sum() == 0
    assert res.n_gt_collision == 1


def test_255_frame_counts_zero_but_stays_in_denominator():
    occ = _empty(2)
    occ[0, 5] = 255  # sample 0: frame of step 5 is past the scene end
    occ[1, 5, 110:114, 96:104] = 1  # sample 1 hits a real box at step 5
    pred = np.concatenate([_straight([1, 2, 3, 4, 5, 5]), _straight([1, 2, 3, 4, 5, 5])])
    gt = np.concatenate([_straight([1, 2, 3, 4, 5, 0]), _straight([1, 2, 3, 4, 5, 5], x=20.0)])
    mask = _ones(2)
    mask[0, 5] = 0
    res = evaluate_planning(pred, gt, mask, occ, per_sample=True)
    assert res.per_sample.gt_collision[0, 5] and not res.per_sample.collision[0, 5]
    assert res.collision_counts.tolist() == [0, 0, 0, 0, 0, 1]
    assert res.collision_per_step[5] == np.float32(0.5)  # 1 of 2 samples: the 255 sample stays counted
    assert res.n_gt_collision == 0  # the only GT hit is on an all-255 frame
    assert res.n_masked_steps == 1


def test_gt_collision_count_needs_a_free_cell_in_a_hit_frame():
    occ = np.full((3, 6, 200, 200), 255, dtype=np.uint8)
    occ[:, [0, 2, 4, 5]] = 0
    occ[1, 3, 150, 20] = 0  # sample 1: one free cell (not a corner) in the otherwise-255 frame of step 3
    occ[2, 0, 99:102, 99:101] = 4  # sample 2: a real GT collision at step 0 (free corners)
    gt = np.zeros((3, 6, 2))
    res = evaluate_planning(gt + [0.0, 9.0], gt, _ones(3), occ, per_sample=True)
    assert res.per_sample.gt_collision.tolist() == [[False, True, False, True, False, False]] * 2 + [
        [True, True, False, True, False, False]]
    assert res.n_gt_collision == 2  # sample 0 only hits all-255 frames
    assert res.collision_counts.tolist() == [0] * 6


def test_l2_of_masked_step_is_zero_and_diluted():
    pred = _straight([1, 2, 3, 4, 5, 6])
    gt = np.concatenate([pred + [3.0, 4.0], pred + [3.0, 4.0]])
    pred2 = np.concatenate([pred, pred])
    mask = _ones(2)
    mask[1, 4] = 0
    res = evaluate_planning(pred2, gt, mask, _empty(2), per_sample=True)
    assert res.per_sample.l2[1, 4] == 0.0 and res.per_sample.l2[0, 4] == 5.0
    assert res.l2_per_step[4] == np.float32(2.5)  # (5 + 0) / 2
    assert res.l2_per_step[3] == np.float32(5.0)


def test_point_outside_grid_is_skipped_but_footprint_is_clipped():
    occ = _empty()
    occ[0, :, 100, 199] = 1  # one cell in the right-most column
    pred = np.array([[[60.0, 0.0]] * 6])  # cols trunc(120 + 98..101) = 218..221 -> clipped to 199
    gt = np.array([[[0.0, 0.0]] * 6])
    res = evaluate_planning(pred, gt, _ones(), occ, per_sample=True)
    assert res.collision_counts.tolist() == [1] * 6  # the far point is tested against the border cells
    assert res.per_sample.point_collision.sum() == 0  # col trunc((60 + 49.75) / 0.5) = 219 is off-grid


def test_point_rule_truncates_toward_zero_and_adds_the_value():
    occ = _empty()
    occ[0, :, 99, 0] = 7  # row trunc((0 + 49.75)/0.5) = 99, col 0
    pred = np.array([[[-50.2, 0.0]] * 6])  # (-50.2 + 49.75) / 0.5 = -0.9 -> trunc 0 -> inside
    gt = np.array([[[5.0, 0.0]] * 6])
    res = evaluate_planning(pred, gt, _ones(), occ, per_sample=True)
    assert res.per_sample.point_collision.tolist() == [[7] * 6]
    assert res.point_collision_per_step.tolist() == [7.0] * 6
    pred_out = np.array([[[-50.26, 0.0]] * 6])  # -1.02 -> trunc -1 -> outside
    assert evaluate_planning(pred_out, gt, _ones(), occ, per_sample=True).per_sample.point_collision.sum() == 0


def test_box_at_the_border_is_hit_by_clipped_footprint():
    occ = _empty()
    occ[0, :, 95:110, 0] = 1  # left-most column
    far_left = np.array([[[-70.0, 0.0]] * 6])
    near = np.array([[[-45.0, 0.0]] * 6])  # cols trunc(-90 + 98..101) = 8..11: clear of col 0
    res = evaluate_planning(np.concatenate([far_left, near]), np.zeros((2, 6, 2)) + [30.0, 0.0], _ones(2),
                            np.repeat(occ, 2, axis=0), per_sample=True)
    assert res.per_sample.collision.tolist() == [[True] * 6, [False] * 6]


def test_far_top_right_corner_of_last_sample():
    occ = _empty(2)
    occ[1, 5, 199, 199] = 1  # the very last byte of the array
    pred = np.zeros((2, 6, 2))
    pred[1, 5] = [99.0, 99.0]  # clipped to row 199, cols 199
    res = evaluate_planning(pred, np.zeros((2, 6, 2)), _ones(2), occ, per_sample=True)
    assert res.per_sample.collision.sum() == 1 and res.per_sample.collision[1, 5]


def test_inputs_unchanged_after_call():
    rng = np.random.default_rng(3)
    pred, gt = rng.normal(0, 5, (4, 6, 2)), rng.normal(0, 5, (4, 6, 2))
    mask, occ = _ones(4), (rng.random((4, 6, 200, 200)) < 0.1).astype(np.uint8)
    copies = [a.copy() for a in (pred, gt, mask, occ)]
    evaluate_planning(pred, gt, mask, occ, per_sample=True)
    for a, b in zip((pred, gt, mask, occ), copies, strict=True):
        np.testing.assert_array_equal(a, b)


def test_step_and_coordinate_masks_are_equivalent():
    rng = np.random.default_rng(4)
    pred, gt = rng.normal(0, 5, (5, 6, 2)), rng.normal(0, 5, (5, 6, 2))
    m6 = (rng.random((5, 6)) < 0.7).astype(float)
    a = evaluate_planning(pred, gt, m6, _empty(5), per_sample=True)
    b = evaluate_planning(pred, gt, np.repeat(m6[..., None], 2, axis=-1), _empty(5), per_sample=True)
    assert a.to_dict() == b.to_dict()


# ------------------------------------------------------------------------------------------------ conventions
def _hand_per_sample() -> PlanningPerSample:
    # 4 samples; L2 per step identical for all samples: 1..6 m; collisions per step: counts [0, 1, 2, 0, 4, 1]
    l2 = np.tile(np.arange(1.0, 7.0), (4, 1))
    col = np.zeros((4, 6), dtype=bool)
    col[0, 1] = col[[1, 2], 2] = col[:, 4] = col[3, 5] = True
    z = np.zeros((4, 6), dtype=bool)
    return PlanningPerSample(l2=l2, collision=col, gt_collision=z, point_collision=np.zeros((4, 6), np.int64),
                             pred_hit=col, masked=z)


def test_uniad_vs_stp3_aggregation_on_hand_vector():
    per = _hand_per_sample()
    uni, stp = summarise(per, 0, "uniad"), summarise(per, 0, "stp3")
    assert uni.l2 == {"1s": 2.0, "2s": 4.0, "3s": 6.0, "avg": 4.0}
    assert stp.l2 == pytest.approx({"1s": 1.5, "2s": 2.5, "3s": 3.5, "avg": 2.5})
    # rates per step: [0, .25, .5, 0, 1, .25]
    assert uni.collision == pytest.approx({"1s": 25.0, "2s": 0.0, "3s": 25.0, "avg": 50.0 / 3}, rel=1e-6)
    assert stp.collision == pytest.approx({"1s": 12.5, "2s": 18.75, "3s": 2.0 / 6 * 100,
                                           "avg": (12.5 + 18.75 + 200 / 6) / 3}, rel=1e-6)
    anyc = summarise(per, 0, "any_within_horizon")  # samples with any collision up to step 1, 3, 5
    assert anyc.collision == pytest.approx({"1s": 25.0, "2s": 75.0, "3s": 100.0, "avg": 200.0 / 3}, rel=1e-6)


@pytest.mark.parametrize("name", ["uniad", "stp3", "any_within_horizon"])
def test_avg_is_mean_of_three_columns(name):
    rng = np.random.default_rng(5)
    pred, gt = rng.normal(0, 5, (30, 6, 2)), rng.normal(0, 5, (30, 6, 2))
    occ = (rng.random((30, 6, 200, 200)) < 0.1).astype(np.uint8)
    res = evaluate_planning(pred, gt, _ones(30), occ, convention=name)
    for table in (res.l2, res.collision, res.l2_float64, res.collision_float64):
        assert table["avg"] == pytest.approx(np.mean([table["1s"], table["2s"], table["3s"]]), rel=1e-6)


def test_presets_registered_and_round_trip():
    assert get_metric("uniad").kind == "planning" and get_metric("stp3").preset.averaging == "mean_upto"
    p = get_planning_preset("stp3")
    assert "pedestrian" in p.occupancy_classes and "pedestrian" not in get_planning_preset("uniad").occupancy_classes
    assert PlanningPreset.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(KeyError, match="valid"):
        get_planning_preset("no-such-preset")


def test_result_to_dict_is_json_and_round_trips():
    rng = np.random.default_rng(6)
    pred, gt = rng.normal(0, 5, (3, 6, 2)), rng.normal(0, 5, (3, 6, 2))
    res = evaluate_planning(pred, gt, _ones(3), _empty(3), convention="stp3", per_sample=True)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["preset"]["ego_length"] == 4.084 and d["preset"]["averaging"] == "mean_upto"
    assert "float32" in d["accumulation"]
    assert PlanningResult.from_dict(d).to_dict() == d


# ------------------------------------------------------------------------------------------------ validation
def test_leading_current_step_is_an_error():
    with pytest.raises(ValueError, match=r"pred\[:, 1:\]"):
        evaluate_planning(np.zeros((2, 7, 2)), np.zeros((2, 6, 2)), _ones(2), _empty(2))
    with pytest.raises(ValueError, match=r"occupancy\[:, 1:\]"):
        evaluate_planning(np.zeros((1, 6, 2)), np.zeros((1, 6, 2)), _ones(), np.zeros((1, 7, 200, 200), np.uint8))


@pytest.mark.parametrize("kwargs, err, match", [
    ({"gt": np.zeros((2, 6, 2))}, ValueError, "differs from pred"),
    ({"gt_mask": np.full((1, 6), 2.0)}, ValueError, "0 or 1"),
    ({"occupancy": np.zeros((1, 6, 200, 200), np.float32)}, TypeError, "uint8"),
    ({"occupancy": np.zeros((1, 6, 100, 100), np.uint8)}, ValueError, "occupancy"),
    ({"pred": np.full((1, 6, 2), np.nan)}, ValueError, "non-finite"),
    ({"pred": np.zeros((6, 2))}, ValueError, r"pred\[None\]"),
])
def test_bad_inputs_raise_clear_errors(kwargs, err, match):
    args = {"pred": np.zeros((1, 6, 2)), "gt": np.zeros((1, 6, 2)), "gt_mask": _ones(), "occupancy": _empty()}
    args.update(kwargs)
    with pytest.raises(err, match=match):
        evaluate_planning(**args)


# ------------------------------------------------------------------------------------------------- parity
def _random_case(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal([0.0, 2.5], [0.6, 1.5], (n, 6, 2)), axis=1)
    pred = gt + rng.normal(0, 1.5, (n, 6, 2))
    far = rng.random(n) < 0.1  # some trajectories leave the grid (clip + point skip)
    pred[far] *= 12.0
    occ = np.zeros((n, 6, 200, 200), dtype=np.uint8)
    for i in range(n):
        for _ in range(rng.integers(0, 12)):  # anywhere, incl. boxes cut by the border
            r, c = rng.integers(-5, 200, 2)
            occ[i, :, max(r, 0):r + rng.integers(2, 12), max(c, 0):c + rng.integers(2, 8)] = rng.choice([1, 3])
        for _ in range(rng.integers(0, 3)):  # near the ego path, in some frames only
            r, c = rng.integers(100, 140), rng.integers(92, 106)
            occ[i, rng.random(6) < 0.6, r:r + 8, c:c + 4] = 1
    mask = np.ones((n, 6, 2))
    for i in np.flatnonzero(rng.random(n) < 0.15):
        k = rng.integers(0, 6)
        mask[i, k:], gt[i, k:], occ[i, k:] = 0, 0, 255
    return pred, gt, mask, occ


def test_randomised_parity_with_per_sample_reference():
    pred, gt, mask, occ = _random_case(300, seed=11)
    res = evaluate_planning(pred, gt, mask, occ, per_sample=True)
    ref = reference_planning(pred, gt, mask, occ)
    np.testing.assert_allclose(res.per_sample.l2, ref["l2"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.per_sample.gt_collision, ref["gt_hit"])
    np.testing.assert_array_equal(res.per_sample.collision, ref["box_col"])
    np.testing.assert_array_equal(res.per_sample.point_collision, ref["point_col"])
    assert res.n_gt_collision == ref["gt_collision"]
    assert res.collision_counts.sum() > 10 and res.per_sample.gt_collision.sum() > 10  # non-trivial case
    np.testing.assert_array_equal(res.l2_per_step, ref["L2"])  # float32 state reproduced bit for bit
    np.testing.assert_array_equal(res.collision_per_step, ref["obj_box_col"])
    np.testing.assert_array_equal(res.point_collision_per_step, ref["obj_col"])
    l2_row, col_row = reference_table_uniad(ref["L2"], ref["obj_box_col"])
    assert [res.l2[k] for k in ("1s", "2s", "3s", "avg")] == [float(v) for v in l2_row]
    assert [res.collision[k] for k in ("1s", "2s", "3s", "avg")] == [float(v) for v in col_row]
    np.testing.assert_allclose(res.l2_per_step, res.l2_per_step_float64, rtol=1e-6)


def test_non_contiguous_and_other_dtypes_match_fast_path():
    pred, gt, mask, occ = _random_case(40, seed=12)
    base = evaluate_planning(pred, gt, mask, occ, per_sample=True).to_dict()
    for variant in (np.asfortranarray(occ), occ.astype(np.int16), occ[:, :, ::-1, :][:, :, ::-1, :]):
        assert evaluate_planning(pred, gt, mask, variant, per_sample=True).to_dict() == base
    p32, g32 = pred.astype(np.float32), gt.astype(np.float32)
    f32 = evaluate_planning(p32, g32, mask, occ, per_sample=True)
    assert f32.n_samples == 40
    # float32 inputs are widened to float64 (exactly), then scored as usual: L2 per sample and step by numpy,
    # sqrt(sum over x, y of (pred - gt)^2 * mask), from the float32 values
    p64, g64 = p32.astype(np.float64), g32.astype(np.float64)
    l2 = np.sqrt((((p64 - g64) ** 2) * mask).sum(axis=-1))
    np.testing.assert_allclose(f32.per_sample.l2, l2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f32.l2_per_step_float64, l2.mean(axis=0), rtol=0, atol=1e-12)
    assert f32.to_dict() == evaluate_planning(p64, g64, mask, occ, per_sample=True).to_dict()
    # float32 rounding moves a waypoint by <= 2^-24 relative: the L2 table stays within float32 precision of the
    # float64 inputs' table; on this case no footprint edge sits within that distance of a cell boundary, so the
    # collision counts (4 collisions in 40 samples) are those of the float64 inputs
    for key in ("1s", "2s", "3s", "avg"):
        assert f32.l2[key] == pytest.approx(base["l2"][key], rel=1e-5)
    assert f32.collision_counts.tolist() == base["collision_counts"] == [1, 0, 2, 1, 0, 0]
