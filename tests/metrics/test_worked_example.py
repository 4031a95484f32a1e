"""The worked examples and the penalty table of ``docs/metrics.md`` are what the code returns.

The inputs below are the ones the page describes; the expected numbers are the page's (rounded to 4 decimals),
and each of them is also looked up in the page text, so changing either the code or the page fails here.
The planning numbers can be checked by hand from the per-step table of the page; the NaviTrace ones from the
term-by-term derivation next to them.
"""

from __future__ import annotations

import json
import math
import re
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.metrics.navitrace.parse import parse_trace, to_pixels
from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS
from rbencore_nav.metrics.navitrace.scoring import score_response, score_trace
from rbencore_nav.metrics.planning.occupancy import BoxBEV, occupancy_from_boxes
from rbencore_nav.metrics.planning.scoring import evaluate_planning

DOC = Path(__file__).resolve().parents[2] / "docs" / "metrics.md"


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


def _in_doc(doc: str, value: float) -> None:
    assert f"{value:.4f}".rstrip("0").rstrip(".") in doc or f"{value:.4f}" in doc, f"{value:.4f} not in {DOC.name}"


# ----------------------------------------------------------------------------------------------- planning


def _planning_inputs(convention: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    gt_a = np.array([[0.0, 1.5 * (k + 1)] for k in range(6)])
    pred_a = gt_a + np.array([[0.2 * (k + 1), 0.0] for k in range(6)])
    car = BoxBEV(x=2.6, y=6.0, width=2.0, length=4.5, yaw=math.pi / 2, category="car")
    ped = BoxBEV(x=1.3, y=4.0, width=0.6, length=0.6, yaw=0.0, category="pedestrian")
    gt_b = np.array([[0.0, 2.0 * (k + 1)] for k in range(4)] + [[0.0, 0.0]] * 2)
    pred_b = np.array([[0.0, 2.0 * (k + 1) - 1.0] for k in range(4)] + [[0.0, 7.0]] * 2)
    lead = BoxBEV(x=0.0, y=4.4, width=1.8, length=4.0, yaw=math.pi / 2, category="car")
    occ_a = occupancy_from_boxes([[car, ped]] * 6, convention=convention)
    occ_b = occupancy_from_boxes([[lead], [], [], [], None, None], convention=convention)
    mask = np.stack([np.ones(6), np.array([1, 1, 1, 1, 0, 0])])
    return np.stack([pred_a, pred_b]), np.stack([gt_a, gt_b]), mask, np.stack([occ_a, occ_b])


PLANNING = {  # preset: (L2 1s 2s 3s avg, Col % 1s 2s 3s avg, per-step collision fraction)
    "uniad": ((0.7, 0.9, 0.6, 0.7333), (0.0, 0.0, 50.0, 16.6667), (0, 0, 0, 0, 0.5, 0.5)),
    "stp3": ((0.65, 0.75, 0.6833, 0.6944), (0.0, 25.0, 33.3333, 19.4444), (0, 0, 0.5, 0.5, 0.5, 0.5)),
}


@pytest.mark.parametrize("convention", sorted(PLANNING))
def test_planning_worked_example(convention: str, doc: str) -> None:
    l2, col, col_step = PLANNING[convention]
    res = evaluate_planning(*_planning_inputs(convention), convention=convention, per_sample=True)
    keys = ("1s", "2s", "3s", "avg")
    assert [res.l2[k] for k in keys] == pytest.approx(l2, abs=5e-5)
    assert [res.collision[k] for k in keys] == pytest.approx(col, abs=5e-5)
    assert res.l2_per_step_float64 == pytest.approx([0.6, 0.7, 0.8, 0.9, 0.5, 0.6], abs=1e-12)
    assert res.collision_per_step == pytest.approx(col_step)
    assert (res.n_samples, res.n_gt_collision, res.n_masked_steps) == (2, 1, 2)
    assert res.per_sample.collision[1].sum() == 0 and res.per_sample.pred_hit[1].tolist() == [1, 0, 0, 0, 1, 1]
    row = f"| `{convention}` | " + " | ".join(f"{v:.4f}" for v in (*l2, *col)) + " |"
    assert row in doc


# ---------------------------------------------------------------------------------------------- navitrace

H, W = 100, 120
GT = np.array([[60.0, 95.0], [60.0, 50.0], [60.0, 5.0]])
FAR = np.array([[60.0, 95.0], [50.0, 75.0], [40.0, 55.0], [30.0, 35.0], [20.0, 15.0]])
NEAR = np.array([[60.0, 95.0], [100.0, 10.0]])
ANSWER = "[[0.5, 0.95], [0.67, 0.5], [0.84, 0.1]]"


def _seg() -> np.ndarray:
    seg = np.full((H, W), 13, dtype=np.int64)  # road
    seg[:, 40:80] = 15  # sidewalk
    return seg


@pytest.mark.parametrize("preset", ["navitrace", "navitrace-strict"])
def test_navitrace_worked_example(preset: str, doc: str) -> None:
    assert to_pixels(parse_trace(ANSWER), W, H).tolist() == [[60, 95], [80, 50], [100, 10]]
    human = score_response(ANSWER, [GT], _seg(), "Human", (W, H), preset)
    assert (human.dtw, human.fde, human.penalty) == pytest.approx((60.3113, 40.3113, 36.7816), abs=5e-5)
    assert human.penalty == pytest.approx(10 * 320 / 87)
    assert (human.cost, human.score) == pytest.approx((137.4042, 95.7522), abs=5e-5)
    bike = score_response(ANSWER, [GT], _seg(), "Bicycle", (W, H), preset)
    assert (bike.penalty, bike.cost, bike.score) == pytest.approx((0.0, 100.6226, 96.8893), abs=5e-5)
    for v in (human.dtw, human.fde, human.penalty, human.cost, human.score, bike.cost, bike.score):
        _in_doc(doc, v)


def test_navitrace_worked_example_quirks(doc: str) -> None:
    seg = _seg()
    one = {p: score_response("[[0.5, 0.5]]", [GT], seg, "Human", (W, H), p) for p in ("navitrace", "navitrace-strict")}
    assert not one["navitrace"].valid and one["navitrace"].reason == "single_point"
    assert (one["navitrace-strict"].dtw, one["navitrace-strict"].fde, one["navitrace-strict"].cost) == (90.0, 45.0, 135.0)
    text = "start 0.5 0.95, end 0.5 0.05"
    assert score_response(text, [GT], seg, "Human", (W, H), "navitrace").score == 100.0
    assert score_response(text, [GT], seg, "Human", (W, H), "navitrace-strict").reason == "unparseable"
    pred = to_pixels(parse_trace(ANSWER), W, H)
    ref = [score_trace(pred, gts, seg, "Human", "navitrace") for gts in ([FAR, NEAR], [NEAR, FAR])]
    strict = [score_trace(pred, gts, seg, "Human", "navitrace-strict") for gts in ([FAR, NEAR], [NEAR, FAR])]
    assert [r.cost for r in ref] == pytest.approx([2.0826, 2.5], abs=5e-5)
    assert [r.cost for r in strict] == pytest.approx([2.5, 2.5])
    for v in (one["navitrace-strict"].score, ref[0].cost, ref[0].score, ref[1].score, strict[0].score):
        _in_doc(doc, v)


# ------------------------------------------------------------------------------------------ penalty table


def test_doc_penalty_table_equals_the_data_file(doc: str) -> None:
    data = json.loads(resources.files("rbencore_nav.metrics.navitrace").joinpath("penalties.json")
                      .read_text(encoding="utf-8"))
    header = "| id | class | " + " | ".join(EMBODIMENTS) + " |"
    assert header in doc
    rows = re.findall(r"^\| (\d+) \| ([^|]+?) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|$", doc, flags=re.M)
    assert [(int(i), name, *map(int, vals)) for i, name, *vals in rows] == [
        (c["id"], c["name"], *(c["raw"][e] for e in EMBODIMENTS)) for c in data["classes"]]
