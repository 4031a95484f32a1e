"""NaviTrace score: hand-computed cases, every reference quirk, randomized parity with the reference
re-implementation, parsing, presets and aggregation."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from rbencore_nav.metrics.navitrace import geometry as ntg
from rbencore_nav.metrics.navitrace import parse as ntparse
from rbencore_nav.metrics.navitrace import presets as ntp
from rbencore_nav.metrics.navitrace import reference as ref
from rbencore_nav.metrics.navitrace import scoring as nt
from rbencore_nav.metrics.navitrace import summary as nts
from rbencore_nav.metrics.registry import get_metric

ROAD = 13  # Human/Legged/Wheeled raw 400 -> 320; Bicycle 0
SIDEWALK = 15  # Human 0; Bicycle raw 400 -> 320
BAD = 3234.75


def _score(cost: float) -> float:
    return (BAD - cost) / BAD * 100


def _road(h: int = 100, w: int = 140) -> np.ndarray:
    return np.full((h, w), ROAD, dtype=np.int64)


def _ref_score(pred, gts, seg, emb) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return ref.score(np.asarray(pred).tolist(), [np.asarray(g).tolist() for g in gts], seg, emb)


VERTICAL_GT = np.array([[50.0, 10.0], [50.0, 90.0]])


# ------------------------------------------------------------------------------------------ hand-computed


@pytest.mark.parametrize("preset", ["navitrace", "navitrace-strict"])
def test_prediction_equal_to_gt_scores_100(preset: str) -> None:
    gt = np.array([[70.0, 95.0], [72.0, 60.0], [90.0, 20.0]])
    r = nt.score_trace(gt.astype(int), [gt.copy(), gt + 30], _road(), "Human", preset)
    assert (r.score, r.cost, r.dtw, r.fde, r.penalty, r.valid, r.reason, r.best_gt) == (100.0, 0, 0, 0, 0, True, "", 0)


def test_constant_offset_dtw_in_score() -> None:
    gt = np.column_stack([np.full(5, 60.0), np.linspace(90.0, 10.0, 5)])
    r = nt.score_trace(gt + [10, 0], [gt], _road(), "Human")
    assert (r.dtw, r.fde, r.penalty) == (pytest.approx(50.0), pytest.approx(10.0), 0.0)
    assert r.score == pytest.approx(_score(60.0), abs=1e-12)


def test_band_edge_35px_is_free_36px_pays_full_value() -> None:
    at35 = nt.score_trace([[85, 10], [85, 90]], [VERTICAL_GT], _road(), "Human")
    assert (at35.dtw, at35.fde, at35.penalty) == (70.0, 35.0, 0.0)
    assert at35.score == pytest.approx(_score(105.0), abs=1e-12)
    at36 = nt.score_trace([[86, 10], [86, 90]], [VERTICAL_GT], _road(), "Human")
    assert at36.penalty == 400 * 0.8
    assert at36.score == pytest.approx(_score(72.0 + 36.0 + 320.0), abs=1e-12)
    bike = nt.score_trace([[86, 10], [86, 90]], [VERTICAL_GT], _road(), "Bicycle")  # Road costs a bicycle 0
    assert bike.penalty == 0.0


def test_ignore_label_and_unknown_ids_cost_nothing() -> None:
    seg = np.full((100, 140), 65, dtype=np.int64)
    seg[:, 120:] = 200
    r = nt.score_trace([[100, 10], [130, 90]], [VERTICAL_GT], seg, "Human")
    assert r.penalty == 0.0


def test_class_values_table() -> None:
    human = ntp.class_values("Human")
    assert human.shape == (65,) and human[ROAD] == 320.0 and human[28] == 150 * 0.8 and human[SIDEWALK] == 0.0
    assert ntp.class_values("Bicycle")[SIDEWALK] == 320.0 and ntp.class_values("Wheeled Robot")[28] == 640.0
    assert np.array_equal(ntp.class_values("Human"), ntp.class_values("Legged Robot"))
    assert ntp.EMBODIMENTS == ("Human", "Legged Robot", "Wheeled Robot", "Bicycle")
    with pytest.raises(ValueError, match="unknown embodiment 'human'"):
        ntp.class_values("human")


# The published NaviTrace penalty table, typed here value by value: leggedrobotics/navitrace_evaluation
# src/category_penalty.tsv at commit 2a7bfcb (class names joined through src/mask2former_config.json id2label),
# printed as Table IV (App. B) of Windecker et al., "NaviTrace", arXiv 2510.26909 v3. Raw values; the scorer
# multiplies them by 0.8 ("Adjust scale"). (id, class, Human, Legged Robot, Wheeled Robot, Bicycle)
PUBLISHED_PENALTIES = (
    (0, 'Bird', 0, 0, 0, 0),
    (1, 'Ground Animal', 200, 200, 300, 600),
    (2, 'Curb', 200, 200, 300, 300),
    (3, 'Fence', 600, 600, 600, 600),
    (4, 'Guard Rail', 600, 600, 600, 600),
    (5, 'Barrier', 800, 800, 800, 800),
    (6, 'Wall', 1000, 1000, 1000, 1000),
    (7, 'Bike Lane', 500, 500, 500, 0),
    (8, 'Crosswalk - Plain', 0, 0, 0, 0),
    (9, 'Curb Cut', 0, 0, 0, 0),
    (10, 'Parking', 400, 400, 400, 400),
    (11, 'Pedestrian Area', 0, 0, 0, 0),
    (12, 'Rail Track', 400, 400, 600, 600),
    (13, 'Road', 400, 400, 400, 0),
    (14, 'Service Lane', 400, 400, 400, 0),
    (15, 'Sidewalk', 0, 0, 0, 400),
    (16, 'Bridge', 0, 0, 0, 0),
    (17, 'Building', 1000, 1000, 1000, 1000),
    (18, 'Tunnel', 0, 0, 0, 0),
    (19, 'Person', 200, 200, 200, 400),
    (20, 'Bicyclist', 200, 200, 200, 200),
    (21, 'Motorcyclist', 500, 500, 500, 500),
    (22, 'Other Rider', 500, 500, 500, 500),
    (23, 'Lane Marking - Crosswalk', 0, 0, 0, 0),
    (24, 'Lane Marking - General', 0, 0, 0, 0),
    (25, 'Mountain', 1000, 1000, 1000, 1000),
    (26, 'Sand', 100, 100, 500, 500),
    (27, 'Sky', 1000, 1000, 1000, 1000),
    (28, 'Snow', 150, 150, 800, 800),
    (29, 'Terrain', 800, 800, 800, 800),
    (30, 'Vegetation', 800, 800, 800, 800),
    (31, 'Water', 1000, 1000, 1000, 1000),
    (32, 'Banner', 800, 800, 800, 800),
    (33, 'Bench', 300, 300, 300, 300),
    (34, 'Bike Rack', 500, 500, 500, 500),
    (35, 'Billboard', 800, 800, 800, 800),
    (36, 'Catch Basin', 100, 100, 200, 200),
    (37, 'CCTV Camera', 0, 0, 0, 0),
    (38, 'Fire Hydrant', 500, 500, 500, 500),
    (39, 'Junction Box', 500, 500, 500, 500),
    (40, 'Mailbox', 300, 300, 300, 300),
    (41, 'Manhole', 0, 0, 0, 0),
    (42, 'Phone Booth', 400, 400, 400, 400),
    (43, 'Pothole', 300, 300, 300, 600),
    (44, 'Street Light', 300, 300, 300, 300),
    (45, 'Pole', 300, 300, 300, 300),
    (46, 'Traffic Sign Frame', 300, 300, 300, 300),
    (47, 'Utility Pole', 300, 300, 300, 300),
    (48, 'Traffic Light', 300, 300, 300, 300),
    (49, 'Traffic Sign (Back)', 500, 500, 500, 500),
    (50, 'Traffic Sign (Front)', 500, 500, 500, 500),
    (51, 'Trash Can', 400, 400, 400, 400),
    (52, 'Bicycle', 400, 400, 400, 400),
    (53, 'Boat', 500, 500, 500, 500),
    (54, 'Bus', 800, 800, 800, 800),
    (55, 'Car', 800, 800, 800, 800),
    (56, 'Caravan', 800, 800, 800, 800),
    (57, 'Motorcycle', 800, 800, 800, 800),
    (58, 'On Rails', 800, 800, 800, 800),
    (59, 'Other Vehicle', 800, 800, 800, 800),
    (60, 'Trailer', 800, 800, 800, 800),
    (61, 'Truck', 800, 800, 800, 800),
    (62, 'Wheeled Slow', 800, 800, 800, 800),
    (63, 'Car Mount', 800, 800, 800, 800),
    (64, 'Ego Vehicle', 800, 800, 800, 800),
)


def test_penalty_table_equals_the_published_table_value_by_value() -> None:
    """Our data file, the fast scorer's class values and the test oracle's lookup, each against the literal
    published table above (so a wrong value shared by the fast code and the oracle, which read the same file,
    is caught)."""
    from importlib import resources

    assert [row[0] for row in PUBLISHED_PENALTIES] == list(range(65))
    data = json.loads(resources.files("rbencore_nav.metrics.navitrace").joinpath("penalties.json")
                      .read_text(encoding="utf-8"))
    assert data["embodiments"] == list(ntp.EMBODIMENTS) and data["ignore_value"] == 65
    assert [(c["id"], c["name"], *(c["raw"][e] for e in ntp.EMBODIMENTS)) for c in data["classes"]] == [
        tuple(row) for row in PUBLISHED_PENALTIES]
    for k, emb in enumerate(ntp.EMBODIMENTS):
        published = [0.8 * row[2 + k] for row in PUBLISHED_PENALTIES]
        assert ntp.class_values(emb).tolist() == published, emb
        assert ref.penalty_lookup(emb) == dict(enumerate(published)), emb
    # effective values named in the spec: 1000 -> 800, 400 -> 320, 150 -> 120
    assert (ntp.class_values("Human")[6], ntp.class_values("Human")[13], ntp.class_values("Human")[28]) == (
        800.0, 320.0, 120.0)


def test_to_pixels_truncates_and_never_clips() -> None:
    px = ntparse.to_pixels(np.array([[0.5, 0.95], [0.9999, 0.0], [-0.0005, 1.2], [-0.3, 0.5]]), 1441, 1081)
    assert px.dtype == np.int64
    assert px.tolist() == [[720, 1026], [1440, 0], [0, 1297], [-432, 540]]
    with pytest.raises(ValueError, match="non-finite"):
        ntparse.to_pixels([[np.nan, 0.5]], 10, 10)


# ---------------------------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(("text", "expected"), [
    ("[[0.5, 0.95], [0.52, 0.6]]", [[0.5, 0.95], [0.52, 0.6]]),
    ("Sure! ((0.1,0.2), (0.3,0.4)) done", [[0.1, 0.2], [0.3, 0.4]]),
    ("start 0.5 0.9 then 0.4, 0.3", [[0.5, 0.9], [0.4, 0.3]]),  # number-pairing fallback
    ("[[0.1, 0.2, 0.3, 0.4]]", [[0.1, 0.2], [0.3, 0.4]]),  # pair check fails -> fallback pairs 4 numbers
    ("[[-0.1, 1]] and later [[0.2, 0.2]]", [[-0.1, 1.0]]),  # first match only
    ("0.1 0.2 0.3", None), ("", None), ("no numbers", None), (None, None),
    ("[[1., 2.]] 3 4", None),  # matched list is invalid JSON: invalid, no fallback
    ("[[0.5], [0.5, 0.5]]", None),  # pair check fails, fallback has 3 numbers
])
def test_parse_trace_reference_rules(text: str | None, expected: list | None) -> None:
    got = ntparse.parse_trace(text)
    if expected is None:
        assert got is None
    else:
        assert got.dtype == np.float64 and got.tolist() == expected


def test_parse_trace_strict_has_no_fallback() -> None:
    assert ntparse.parse_trace_strict("[[0.5, 0.95], [0.5, 0.6]]").tolist() == [[0.5, 0.95], [0.5, 0.6]]
    assert ntparse.parse_trace_strict("((0.1, 0.2))").tolist() == [[0.1, 0.2]]
    for text in ("0.5 0.9 0.4 0.3", "[[0.1, 0.2, 0.3, 0.4]]", "[[1., 2.]]", "[]", None):
        assert ntparse.parse_trace_strict(text) is None


def test_score_response_uses_the_preset_parser() -> None:
    seg = _road()
    text = "go 0.357 0.1 then 0.357 0.9"  # x = int(0.357 * 140) = 49, y = 10 / 90
    lax = nt.score_response(text, [VERTICAL_GT], seg, "Human", image_size=(140, 100))
    assert lax.valid and lax.dtw == pytest.approx(2.0)  # 1 px off at both ends
    strict = nt.score_response(text, [VERTICAL_GT], seg, "Human", image_size=(140, 100), preset="navitrace-strict")
    assert (strict.valid, strict.reason) == (False, "unparseable")


# ---------------------------------------------------------------------------------------------- quirks


def test_q1_single_point_prediction_is_nan_but_strict_repeats_it() -> None:
    gt = np.array([[50.0, 50.0], [50.0, 60.0], [50.0, 70.0]])
    r = nt.score_trace([[50, 50]], [gt], _road(), "Human")
    assert math.isnan(r.score) and (r.valid, r.reason) == (False, "single_point")
    assert math.isnan(_ref_score([[50, 50]], [gt], _road(), "Human"))
    s = nt.score_trace([[50, 50]], [gt], _road(), "Human", "navitrace-strict")
    # Strict: 3 copies of (50, 50): DTW 0 + 10 + 20, FDE 20, pixel (50, 50) lies on the GT: no penalty.
    assert (s.dtw, s.fde, s.penalty) == (30.0, 20.0, 0.0) and s.score == pytest.approx(_score(50.0))


def test_q2_single_point_gt_swap_is_nan_but_strict_never_swaps() -> None:
    pred = [[50, 50], [50, 60], [50, 70]]
    r = nt.score_trace(pred, [[[50.0, 50.0]]], _road(), "Human")
    assert math.isnan(r.score) and r.reason == "single_point"
    assert math.isnan(_ref_score(pred, [[[50.0, 50.0]]], _road(), "Human"))
    s = nt.score_trace(pred, [[[50.0, 50.0]]], _road(), "Human", "navitrace-strict")
    assert (s.dtw, s.fde, s.penalty) == (30.0, 20.0, 0.0) and s.valid


def test_gt_order_python_min_semantics() -> None:
    good = np.array([[60.0, 90.0], [60.0, 20.0]])
    pred = [[62, 90], [62, 20]]
    alone = nt.score_trace(pred, [good], _road(), "Human")
    finite_nan = nt.score_trace(pred, [good, [[10.0, 10.0]]], _road(), "Human")  # costs [finite, NaN]
    assert finite_nan.score == alone.score and finite_nan.best_gt == 0
    nan_first = nt.score_trace(pred, [[[10.0, 10.0]], good], _road(), "Human")  # NaN first (and carried over)
    assert math.isnan(nan_first.score) and nan_first.best_gt == 0
    assert math.isnan(_ref_score(pred, [[[10.0, 10.0]], good], _road(), "Human"))
    costs = [nt._GTCost(c, 0, 0, 0, 2, 1) for c in (math.nan, 5.0)]
    assert nt._select_python_min(costs) == 0 and nt._select_python_min(costs[::-1]) == 0
    assert min([math.nan, 5.0]) != min([math.nan, 5.0]) and min([5.0, math.nan]) == 5.0  # what is reproduced


def test_coincident_points_are_finite() -> None:
    gt = np.array([[40.0, 90.0], [45.0, 70.0], [50.0, 50.0], [55.0, 30.0], [60.0, 10.0]])
    pred = [[40, 90]] * 3  # zero arc length: the reference's 0/0 gives a constant trace
    r = nt.score_trace(pred, [gt], _road(), "Human")
    assert r.valid and r.score == pytest.approx(_ref_score(pred, [gt], _road(), "Human"), abs=1e-9)
    assert r.score == nt.score_trace(pred, [gt], _road(), "Human", "navitrace-strict").score
    flat_gt = [[50.0, 50.0]] * 2
    g = nt.score_trace([[50, 50], [50, 60], [50, 70]], [flat_gt], _road(), "Human")
    assert g.valid and (g.dtw, g.fde) == (30.0, 20.0)


def test_off_image_prediction() -> None:
    pred = [[200, 10], [260, 90]]
    r = nt.score_trace(pred, [VERTICAL_GT], _road(), "Human")
    assert math.isnan(r.score) and r.reason == "off_image"
    assert math.isnan(_ref_score(pred, [VERTICAL_GT], _road(), "Human"))
    s = nt.score_trace(pred, [VERTICAL_GT], _road(), "Human", "navitrace-strict")
    assert (s.valid, s.reason) == (False, "off_image")


def test_carry_over_differs_from_per_gt_scoring() -> None:
    gt1 = np.column_stack([np.full(20, 20.0), np.linspace(95.0, 5.0, 20)])  # long, far from the prediction
    gt2 = np.array([[100.0, 90.0], [110.0, 60.0], [105.0, 40.0], [115.0, 25.0], [120.0, 10.0]])
    pred = np.array([[100, 90], [108, 50], [120, 10]])
    quirky = nt.score_trace(pred, [gt1, gt2], _road(), "Human")
    alone = nt.score_trace(pred, [gt2], _road(), "Human")
    strict = nt.score_trace(pred, [gt1, gt2], _road(), "Human", "navitrace-strict")
    assert quirky.best_gt == 1 and strict.best_gt == 1
    assert strict.score == alone.score
    assert quirky.cost > alone.cost + 10.0  # GT 2 sees the prediction resampled to 20 points (39.9 vs 26.3)
    assert quirky.score == pytest.approx(_ref_score(pred, [gt1, gt2], _road(), "Human"), abs=1e-9)
    reordered = nt.score_trace(pred, [gt2, gt1], _road(), "Human")
    assert reordered.score == alone.score  # order dependence of the reference


def test_strict_matches_any_gt_and_is_order_invariant() -> None:
    gts = [np.array([[30.0, 95.0], [40.0, 50.0], [35.0, 5.0]]),
           np.array([[70.0, 95.0], [80.0, 70.0], [90.0, 40.0], [100.0, 20.0]]),
           np.array([[120.0, 90.0], [110.0, 10.0]])]
    for j in range(3):
        r = nt.score_trace(gts[j], gts, _road(), "Human", "navitrace-strict")
        assert (r.score, r.best_gt) == (100.0, j)
    pred = np.array([[60, 90], [75, 50], [95, 15]])
    a = nt.score_trace(pred, gts, _road(), "Human", "navitrace-strict")
    b = nt.score_trace(pred, gts[::-1], _road(), "Human", "navitrace-strict")
    assert a.score == b.score and a.cost == b.cost and b.best_gt == 2 - a.best_gt


def test_reference_crashes_become_invalid_rows() -> None:
    seg = _road()
    off_gt = [[300.0, 10.0], [300.0, 90.0]]
    r = nt.score_trace([[50, 10], [50, 90]], [VERTICAL_GT, off_gt], seg, "Human")
    assert (r.valid, r.reason) == (False, "gt_off_image")
    with pytest.raises(ValueError, match="data must be of shape"):  # scipy's KDTree of an empty GT raster
        _ref_score([[50, 10], [50, 90]], [VERTICAL_GT, off_gt], seg, "Human")
    nan_pred = [[50.0, 10.0], [np.nan, 90.0]]
    assert nt.score_trace(nan_pred, [VERTICAL_GT], seg, "Human").reason == "non_finite"
    with pytest.raises(ValueError, match="cannot convert float NaN to integer"):  # int(round(nan))
        _ref_score(nan_pred, [VERTICAL_GT], seg, "Human")
    assert nt.score_trace(np.zeros((0, 2)), [VERTICAL_GT], seg, "Human").reason == "empty"


def test_bad_inputs_raise_clear_errors() -> None:
    seg = _road()
    with pytest.raises(ValueError, match="unknown embodiment 'Robot'"):
        nt.score_trace([[1, 1], [2, 2]], [VERTICAL_GT], seg, "Robot")
    with pytest.raises(ValueError, match="no ground-truth"):
        nt.score_trace([[1, 1], [2, 2]], None, seg, "Human")
    with pytest.raises(ValueError, match="ground truth trace 1"):
        nt.score_trace([[1, 1], [2, 2]], [VERTICAL_GT, np.zeros((0, 2))], seg, "Human")
    with pytest.raises(ValueError, match="integer label ids"):
        nt.score_trace([[1, 1], [2, 2]], [VERTICAL_GT], seg.astype(float), "Human")
    with pytest.raises(KeyError, match="navitrace-strict"):
        nt.score_trace([[1, 1], [2, 2]], [VERTICAL_GT], seg, "Human", "navitrace-lenient")


def test_inputs_are_not_mutated() -> None:
    seg = _road()
    seg[40:60, :] = SIDEWALK
    gts = [VERTICAL_GT.copy(), np.array([[10.0, 90.0], [20.0, 10.0], [30.0, 5.0]])]
    pred = np.array([[80, 90], [70, 40]])
    copies = (seg.copy(), [g.copy() for g in gts], pred.copy())
    for preset in ("navitrace", "navitrace-strict"):
        nt.score_trace(pred, gts, seg, "Human", preset)
    assert np.array_equal(seg, copies[0]) and np.array_equal(pred, copies[2])
    assert all(np.array_equal(g, c) for g, c in zip(gts, copies[1], strict=True))


# --------------------------------------------------------------------------------------------- parity


def _blob_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    cell = int(rng.integers(3, 12))
    small = rng.integers(0, 66, (h // cell + 1, w // cell + 1))
    return np.kron(small, np.ones((cell, cell), dtype=np.int64))[:h, :w].copy()


def _random_case(rng: np.random.Generator) -> tuple:
    h, w = int(rng.integers(25, 90)), int(rng.integers(25, 90))
    gts = [rng.uniform(0, [w - 1, h - 1], (int(rng.integers(1, 9)), 2)) for _ in range(int(rng.integers(1, 4)))]
    pred = rng.integers(-15, [w + 15, h + 15], (int(rng.integers(1, 10)), 2))
    if rng.random() < 0.1:
        pred[:] = pred[0]
    if rng.random() < 0.2:  # a GT-like prediction (small perturbation, half-pixel coordinates)
        g = gts[int(rng.integers(len(gts)))]
        pred = np.round(g + rng.normal(0, 3, g.shape) * 2) / 2
    return pred, gts, _blob_mask(rng, h, w), ntp.EMBODIMENTS[int(rng.integers(4))]


def test_randomized_parity_with_reference() -> None:
    rng = np.random.default_rng(2024)
    n_nan = n_finite = 0
    for _ in range(220):
        pred, gts, seg, emb = _random_case(rng)
        ours = nt.score_trace(pred, gts, seg, emb)
        theirs = _ref_score(pred, gts, seg, emb)
        if math.isnan(theirs):
            n_nan += 1
            assert math.isnan(ours.score) and not ours.valid
        else:
            n_finite += 1
            assert abs(ours.score - theirs) <= 1e-9, (pred, gts, emb)
    assert n_nan >= 20 and n_finite >= 120


def test_strict_equals_reference_without_quirks() -> None:
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(80):
        pred, gts, seg, emb = _random_case(rng)
        gts = gts[:1]
        if len(pred) < 2 or len(gts[0]) < 2 or np.all(pred == pred[0]):
            continue
        ours = nt.score_trace(pred, gts, seg, emb, "navitrace-strict")
        theirs = _ref_score(pred, gts, seg, emb)
        if math.isfinite(theirs):
            checked += 1
            assert abs(ours.score - theirs) <= 1e-9
    assert checked >= 30


def test_penalty_mask_equals_reference_full_image_mask() -> None:
    rng = np.random.default_rng(11)
    for _ in range(15):
        pred, gts, seg, emb = _random_case(rng)
        for gt in gts:
            if len(ntg.rasterize_gt(gt, *seg.shape)):
                assert np.array_equal(ntg.penalty_mask(seg, gt, emb), ref.create_penalty_mask(seg, gt, emb))


# ------------------------------------------------------------------------------------ presets & records


def test_presets_registered_and_round_trip() -> None:
    assert get_metric("navitrace").preset is ntp.NAVITRACE
    assert get_metric("navitrace-strict").preset is ntp.NAVITRACE_STRICT
    d = get_metric("navitrace-strict").to_dict()
    assert d["parameters"]["reference_commit"] == "2a7bfcb" and d["kind"] == "navitrace"
    for p in (ntp.NAVITRACE, ntp.NAVITRACE_STRICT):
        assert ntp.NaviTracePreset.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(ValueError, match="invalid_score"):
        ntp.NaviTracePreset("x", reproduce_quirks=True, strict_parse=False, invalid_score=0.0)


def test_trace_score_round_trip_through_json() -> None:
    ok = nt.score_trace([[85, 10], [85, 90]], [VERTICAL_GT], _road(), "Human")
    bad = nt.score_trace([[50, 50]], [VERTICAL_GT], _road(), "Human")
    for r in (ok, bad):
        back = nts.TraceScore.from_dict(json.loads(json.dumps(r.to_dict())))
        assert back.valid == r.valid and back.reason == r.reason and back.best_gt == r.best_gt
        assert (math.isnan(back.score) and math.isnan(r.score)) or back.score == r.score


# ----------------------------------------------------------------------------------------- aggregation


def _ts(score: float) -> nts.TraceScore:
    ok = math.isfinite(score)
    return nts.TraceScore(score, 0.0 if ok else math.nan, 0.0, 0.0, 0.0, ok, "" if ok else "single_point", 0)


ROWS = [("s1", "Human", ["A", "B"], _ts(80.0)), ("s1", "Bicycle", ["A", "B"], _ts(math.nan)),
        ("s2", "Human", ["B"], _ts(40.0)), ("s3", "Wheeled Robot", [], _ts(10.0))]


def test_aggregate_drops_nan_and_explodes_categories() -> None:
    s = nts.aggregate(ROWS)
    assert s.overall.mean == pytest.approx(130 / 3) and (s.overall.n_rows, s.overall.n_valid) == (4, 3)
    assert s.overall.n_invalid == 1 and s.overall.penalized_mean is None
    assert list(s.per_embodiment) == ["Bicycle", "Human", "Wheeled Robot"]
    assert s.per_embodiment["Human"].mean == 60.0 and math.isnan(s.per_embodiment["Bicycle"].mean)
    assert (s.per_category["A"].mean, s.per_category["A"].n_rows, s.per_category["A"].n_invalid) == (80.0, 2, 1)
    assert (s.per_category["B"].mean, s.per_category["B"].n_rows) == (60.0, 3)
    back = nts.NaviTraceSummary.from_dict(json.loads(json.dumps(s.to_dict())))
    assert back.per_category == s.per_category and back.overall == s.overall


def test_aggregate_invalid_score_strict_only() -> None:
    s = nts.aggregate(ROWS, preset="navitrace-strict", invalid_score=0.0)
    assert s.overall.penalized_mean == pytest.approx(32.5) and s.overall.mean == pytest.approx(130 / 3)
    assert s.per_category["A"].penalized_mean == 40.0 and s.invalid_score == 0.0
    with pytest.raises(ValueError, match="drops invalid rows"):
        nts.aggregate(ROWS, preset="navitrace", invalid_score=0.0)
    with pytest.raises(ValueError, match="row 0"):
        nts.aggregate([("s1", "human", ["A"], _ts(1.0))])


def test_aggregate_matches_pandas_reference_summary() -> None:
    pd = pytest.importorskip("pandas")
    rng = np.random.default_rng(3)
    cats = ["Accessibility", "Visibility", "Social Norms"]
    rows = [(f"s{i}", ntp.EMBODIMENTS[int(rng.integers(4))], list(rng.choice(cats, int(rng.integers(1, 3)), False)),
             _ts(math.nan if rng.random() < 0.2 else float(rng.uniform(-50, 100)))) for i in range(60)]
    df = pd.DataFrame({"embodiment": [r[1] for r in rows], "category": [r[2] for r in rows],
                       "score": [r[3].score for r in rows]})
    s = nts.aggregate(rows)
    assert s.overall.mean == pytest.approx(df["score"].mean(), abs=1e-9)
    assert s.overall.n_invalid == int(df["score"].isna().sum())
    for emb, mean in df.groupby("embodiment")["score"].mean().items():
        assert s.per_embodiment[emb].mean == pytest.approx(mean, abs=1e-9)
    for cat, mean in df.explode("category").groupby("category")["score"].mean().items():
        assert s.per_category[cat].mean == pytest.approx(mean, abs=1e-9)
