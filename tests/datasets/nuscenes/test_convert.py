"""nuScenes-language adapter: generated samples, hand-written (malformed) records, golden paper render."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.core.records import DRIVING_PRIMITIVES, Demonstration, ReasoningTrace
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.nuscenes.convert import (
    boxes_occupancy,
    convert_nuscenes,
    extract_primitives,
    load_annotations,
    parse_ego,
    thought_entries,
)
from rbencore_nav.datasets.nuscenes.samples import PAPER_EXAMPLE_TOKEN, make_nuscenes_samples
from rbencore_nav.encore.sequences import render
from rbencore_nav.evaluation.reference_files import load_planning_gt

SHIPPED = Path(__file__).resolve().parents[3] / "rbencore_nav" / "data" / "samples" / "nuscenes"

PLAN = "Planned Trajectory:\n[(0.05,4.55), (0.09,9.14), (0.12,12.84), (0.19,17.51), (0.22,22.14), (0.25,26.60)]"
EGO = ("*****Ego-States:*****\nCurrent State:\n - Velocity (vx,vy): (-0.01,0.92)\n"
       " - Heading Angular Velocity (v_yaw): (0.00)\n - Acceleration (ax,ay): (-0.00,-0.50)\n"
       " - Can Bus: (-0.74,0.14)\n - Heading Speed: (0.95)\n - Steering: (-0.02)\n"
       "Historical Trajectory (last 2 seconds): [(-0.07,-6.43), (-0.05,-4.34), (-0.02,-2.32), (-0.01,-0.91)]\n"
       "Mission Goal: FORWARD\n")
GPT = ("*****Chain of Thoughts Reasoning:*****\nThoughts:\n"
       " - Notable Objects: car at (4.36,9.56), moving to (4.36,9.57) at 0.5 second\n"
       "   Potential Effects: within the safe zone of the ego-vehicle at 0.5 second\n"
       " - Notable Objects: pedestrian at (3.27,29.81), moving to (3.19,30.03) at 2.5 second\n"
       "   Potential Effects: within the safe zone of the ego-vehicle at 2.5 second\n"
       "Meta Action: CHANE LANE TO RIGHT WITH A CONSTANT SPEED")
COT = ("*****Chain of Thoughts Reasoning:*****\nThoughts:\n - Notable Objects: None\n   Potential Effects: None\n"
       "Driving Plan: MOVE FORWARD WITH A CONSTANT SPEED\n")
PERCEPTION = ("*****Perception Results:*****\nLeading object detections:\nLeading object detected, object type: car, "
              "object id: 2, position: (0.36, 9.56), size: (1.86, 4.72)\n\nFuture trajectories for specific objects:\n"
              "Object type: car, object id: 2, future waypoint coordinates in 6s: [(0.36, 9.60), (0.36, 9.70)]\n\n")


def _record(token: str = "tok1", **over):
    rec = {"token": token, "ego": EGO, "perception": PERCEPTION, "commonsense": "*****Traffic Rules:*****\n- x\n",
           "experiences": None, "reasoning": GPT, "chain_of_thoughts": COT, "planning_target": PLAN}
    rec.update(over)
    return {k: v for k, v in rec.items() if v is not ...}


def _write(tmp_path, records, name="ann.json"):
    path = tmp_path / name
    path.write_text(json.dumps(records), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return make_nuscenes_samples(tmp_path_factory.mktemp("nusc"), n_train=8, n_val=6, seed=0)


@pytest.fixture(scope="module")
def converted(samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("conv")
    report = convert_nuscenes(samples.val, split_file=samples.split, split="val", images_dir=samples.images,
                              out_dir=out)
    return report, [Demonstration.from_dict(r) for _, r in iter_jsonl(out / "demos.jsonl")], out


def test_samples_convert_with_counts_matching_the_raw_fields(samples, converted):
    report, demos, out = converted
    raw = load_annotations(samples.val)
    assert report.n_records == report.n_selected == report.n_converted == len(demos) == 6
    assert [d.id for d in demos] == list(samples.val_tokens)
    expect_src = {"Notable Objects": "reasoning", "Collidable Objects": "chain_of_thoughts",
                  "Driving Plan": "chain_of_thoughts", "Experience": "experiences"}
    for name, src in expect_src.items():
        have = [r["token"] for r in raw if r.get(src) is not None]
        assert report.primitives[name]["present"] == len(have)
        assert [d.id for d in demos if name in d.primitives] == have
        assert report.primitives[name]["absent_tokens"] == [r["token"] for r in raw if r.get(src) is None]
    assert report.images == {"source": "images_dir", "found": 6}
    assert json.loads((out / "report.json").read_text())["n_converted"] == 6


def test_context_never_contains_mission_goal(samples, converted, tmp_path):
    _, demos, _ = converted
    train = convert_nuscenes(samples.train, out_dir=tmp_path)
    demos = demos + [Demonstration.from_dict(r) for _, r in iter_jsonl(tmp_path / "demos.jsonl")]
    assert train.n_converted == 8 and len(demos) == 14
    for d in demos:
        assert "mission goal" not in d.context.text.lower()
        assert d.context.text.startswith("*****Ego States:*****\nCurrent State:\n")
        assert "Historical Trajectory (last 2 seconds):" in d.context.text
        x = d.action[-1, 0]  # the generator's command rule
        assert d.primitives["Mission Goal"] == ("RIGHT" if x >= 2 else "LEFT" if x <= -2 else "FORWARD")


def test_eval_bundle_matches_reference_layout_files(samples, converted):
    """Converter output == generator output. Both call ``boxes_occupancy``, so this checks the layouts (7 frames,
    row flip, token order), not the rasteriser: see test_shipped_occupancy_matches_hand_rasterised_boxes."""
    report, demos, out = converted
    bundle = load_planning_gt(out / "eval_bundle")
    ref = load_planning_gt(samples.metrics, allow_pickle=True)
    assert report.eval_bundle["n_tokens"] == 6 and bundle.tokens == ref.tokens == tuple(d.id for d in demos)
    np.testing.assert_allclose(bundle.traj, ref.traj)
    np.testing.assert_array_equal(bundle.occ, ref.occ)
    np.testing.assert_array_equal(bundle.occ_stp3, ref.occ_stp3)
    assert (bundle.occ_stp3 >= bundle.occ).all()  # vehicles + pedestrians contains vehicles


def test_golden_render_of_the_paper_example(converted):
    _, demos, _ = converted
    demo = next(d for d in demos if d.id == PAPER_EXAMPLE_TOKEN)
    order = ["Mission Goal", "Perception", "Experience", "Collidable Objects", "Driving Plan", "Notable Objects"]
    seq = render(demo, ReasoningTrace.from_demo(demo, order), "prior", DRIVING_PRIMITIVES)
    # the paper's App. D example (tests/data) with its typesetting mended: no blank line next to a question tag,
    # and the newline the paper lost before the driving-plan tag
    paper = (Path(__file__).parents[2] / "data" / "paper_av_example.txt").read_text(encoding="utf-8")
    mended = re.sub(r"\n\n(?=<)|(?<=\?>)\n\n", "\n", paper).replace("None<What", "None\n<What")
    assert seq.completion == mended
    assert "Mission Goal" not in seq.prompt and "FORWARD" not in seq.prompt


def test_lenient_headers_and_verbatim_text_bugs():
    prims, absent = extract_primitives(_record())
    assert prims["Mission Goal"] == "FORWARD"
    assert prims["Perception"].startswith("Leading object detections:\n") and "in 6s" in prims["Perception"]
    assert prims["Notable Objects"] == "\n".join(GPT.split("\n")[2:6])
    assert prims["Collidable Objects"] == " - Notable Objects: None\n   Potential Effects: None"
    assert prims["Driving Plan"] == "MOVE FORWARD WITH A CONSTANT SPEED"
    assert absent == {"Experience": "field 'experiences' missing or null"}
    ego = parse_ego(EGO.replace("Ego-States", "Ego States"))
    assert ego.mission_goal == "FORWARD" and len(ego.state_lines) == 8


def test_thought_entries_zero_one_many():
    assert thought_entries("Thoughts:\nDriving Plan: STOP") is None
    one = "Thoughts:\n - Notable Objects from Perception: car at (1.00,2.00)\n   Potential Effects from Prediction: x\n"
    assert thought_entries(one + "Meta Action: STOP") == one.split("\n", 1)[1].rstrip("\n")
    assert thought_entries(GPT).count("Notable Objects") == 2


def test_missing_fields_are_counted(tmp_path):
    recs = [_record("a"), _record("b", reasoning=..., chain_of_thoughts=None),
            _record("c", perception="*****Perception Results:*****\n", ego=EGO.replace("Mission Goal: FORWARD\n", ""))]
    report = convert_nuscenes(_write(tmp_path, recs), out_dir=tmp_path / "o")
    p = report.primitives
    assert report.n_converted == 3 and report.n_skipped == 0
    assert p["Notable Objects"]["absent_tokens"] == ["b"]
    assert p["Driving Plan"]["absent_reasons"] == {"field 'chain_of_thoughts' missing or null": 1}
    assert p["Perception"]["absent_reasons"] == {"not found in field 'perception'": 1}
    assert p["Mission Goal"]["absent_tokens"] == ["c"] and p["Experience"]["absent"] == 3
    assert p["Mission Goal"]["absent_reasons"] == {"not found in field 'ego'": 1}
    assert report.source_fields["reasoning"] == 2 and report.source_fields["ego"] == 3
    assert report.eval_bundle["path"] is None and "3 of 3 records have no 'gt_boxes'" in report.eval_bundle["reason"]


@pytest.mark.parametrize("record, match", [
    ({"ego": EGO, "planning_target": PLAN}, r"record 0: field 'token' missing"),
    (_record("bad1", planning_target="Planned Trajectory:\n[(0.1,0.2), (oops)]"),
     r"record 'bad1': field 'planning_target': not a literal"),
    (_record("bad2", planning_target="Planned Trajectory:\n[(0,1), (0,2), (0,3), (0,4), (0,5)]"),
     r"record 'bad2': field 'planning_target': expected 6 points, got 5"),
    (_record("bad3", planning_target=...), r"record 'bad3': field 'planning_target' is missing"),
    (_record("bad4", ego_fut_traj=[[0, 0]] + [[0, 9]] * 6), r"record 'bad4': field 'ego_fut_traj' disagrees"),
])
def test_malformed_records_raise_or_are_skipped(tmp_path, record, match):
    path = _write(tmp_path, [record, _record("good")])
    with pytest.raises(ValueError, match=match):
        convert_nuscenes(path, out_dir=tmp_path / "o")
    report = convert_nuscenes(path, out_dir=tmp_path / "o", skip_invalid=True)
    assert report.n_converted == 1 and report.n_skipped == 1
    (item,) = report.skipped
    assert item["field"] in ("token", "planning_target", "ego_fut_traj") and item["field"] in item["reason"]


def test_duplicate_tokens_and_concatenated_objects(tmp_path):
    path = tmp_path / "cat.json"
    path.write_text(json.dumps(_record("a"), indent=2) + "\n" + json.dumps(_record("a"), indent=2), "utf-8")
    assert len(load_annotations(path)) == 2
    with pytest.raises(ValueError, match="field 'token' 'a' repeated"):
        convert_nuscenes(path, out_dir=tmp_path / "o")
    assert convert_nuscenes(path, out_dir=tmp_path / "o", skip_invalid=True).n_converted == 1


def test_numeric_array_is_preferred_over_text(tmp_path):
    fut = np.array([[0.05, 4.55], [0.09, 9.14], [0.12, 12.84], [0.19, 17.51], [0.22, 22.14], [0.25, 26.6]]) + 0.004
    convert_nuscenes(_write(tmp_path, [_record("a", ego_fut_traj=np.vstack([[0, 0], fut]).tolist())]),
                     out_dir=tmp_path / "o")
    ((_, row),) = iter_jsonl(tmp_path / "o" / "demos.jsonl")
    np.testing.assert_array_equal(row["action"], fut)


def test_split_filter_and_seeded_limit(samples, tmp_path):
    both = _write(tmp_path, load_annotations(samples.train) + load_annotations(samples.val), "all.json")
    val = convert_nuscenes(both, split_file=samples.split, split="val", out_dir=tmp_path / "v")
    assert val.n_records == 14 and val.n_selected == 6
    a = convert_nuscenes(both, limit=5, seed=1, out_dir=tmp_path / "a")
    convert_nuscenes(both, limit=5, seed=1, out_dir=tmp_path / "b")
    convert_nuscenes(both, limit=5, seed=2, out_dir=tmp_path / "c")
    ids = [[r["id"] for _, r in iter_jsonl(tmp_path / x / "demos.jsonl")] for x in "abc"]
    assert a.n_converted == 5 and ids[0] == ids[1] != ids[2]
    order = [r["token"] for r in load_annotations(both)]
    assert ids[0] == sorted(ids[0], key=order.index)
    with pytest.raises(KeyError, match="no split 'test'"):
        convert_nuscenes(both, split_file=samples.split, split="test", out_dir=tmp_path / "t")


def test_image_sources(samples, tmp_path):
    path = _write(tmp_path, [_record("nope")])
    with pytest.raises(ValueError, match=r"record 'nope': field 'image'"):
        convert_nuscenes(path, images_dir=samples.images, out_dir=tmp_path / "o")
    with pytest.raises(ValueError, match="not both"):
        convert_nuscenes(path, images_dir=samples.images, dataroot=tmp_path, out_dir=tmp_path / "o")
    try:  # the devkit is an optional extra; without it --dataroot must fail clearly
        import nuscenes  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="nuscenes-devkit"):
            convert_nuscenes(path, dataroot=tmp_path, out_dir=tmp_path / "o")


def test_relative_image_paths_inside_out_dir(samples, tmp_path):
    import shutil

    shutil.copytree(samples.images, tmp_path / "images")
    convert_nuscenes(samples.val, images_dir=tmp_path / "images", out_dir=tmp_path)
    rows = [r for _, r in iter_jsonl(tmp_path / "demos.jsonl")]
    assert all(r["context"]["images"] == [f"images/{r['id']}.jpg"] for r in rows)


def test_boxes_occupancy_current_frame_and_errors():
    car = {"name": "vehicle.car", "x": 0.0, "y": 10.0, "w": 2.0, "l": 4.0, "yaw": np.pi / 2}
    ped = {"name": "human.pedestrian.adult", "x": 5.0, "y": 5.0, "w": 0.7, "l": 0.7, "yaw": 0.0}
    frames = [[car, ped]] + [[car]] * 4 + [None, None]
    # car: x -1..1, y 8..12 -> vertices round((c + 50) / 0.5): cols 98..102, rows 116..124 (45 cells);
    # pedestrian: x, y 4.65..5.35 -> round(109.3) = 109 .. round(110.7) = 111: rows, cols 109..111 (9 cells)
    car_cells = _rect(range(116, 125), range(98, 103))
    ped_cells = _rect(range(109, 112), range(109, 112))
    occ, occ3 = boxes_occupancy(frames, "t")
    assert occ.shape == (6, 200, 200) and (occ[4:] == 255).all() and (occ3[4:] == 255).all()
    for t in range(4):  # future frames 1..4 hold the car only
        assert _cells(occ[t]) == _cells(occ3[t]) == car_cells
    now, now3 = boxes_occupancy(frames, "t", include_current=True)
    assert now.shape == (7, 200, 200) and np.array_equal(now[1:], occ) and np.array_equal(now3[1:], occ3)
    assert _cells(now[0]) == car_cells and _cells(now3[0]) == car_cells | ped_cells  # the pedestrian: stp3 only
    with pytest.raises(ValueError, match="record 't': field 'gt_boxes' must hold 7 frames"):
        boxes_occupancy(frames[:6], "t")
    with pytest.raises(ValueError, match="frame 2"):
        boxes_occupancy(frames[:2] + [[{"x": 1}]] + frames[3:], "t")


def _rect(rows: range, cols: range) -> set[tuple[int, int]]:
    return {(r, c) for r in rows for c in cols}


def _cells(frame: np.ndarray) -> set[tuple[int, int]]:
    assert set(np.unique(frame).tolist()) <= {0, 1}
    return set(map(tuple, np.argwhere(frame == 1).tolist()))


def _vertex(c: float) -> int:
    """round((c + 50) / 0.5), half to even; refuses a value within 1e-3 of a half (ambiguous under a tiny yaw
    perturbation)."""
    v = (c + 50.0) / 0.5
    assert abs(v - math.floor(v) - 0.5) > 1e-3, c
    return int(np.round(v))


def _hand_vehicle_cells(boxes: list[dict]) -> set[tuple[int, int]]:
    """Cells of the vehicle boxes of one frame by hand, for boxes driving along +-y (yaw = +-pi/2).

    Grid (UniAD occflow, ``docs/metrics.md`` §1.1 and §1.5): x, y in [-50, 50) m, 0.5 m cells, ``[row = y, col = x]``.
    Heading +-y puts the width across (x) and the length along (y); corner c -> vertex round((c + 50) / 0.5);
    the polygon on integer vertices of an axis-aligned box is the inclusive vertex range, clipped to 0..199.
    """
    cells: set[tuple[int, int]] = set()
    for b in boxes:
        if not b["name"].startswith("vehicle."):
            continue
        assert abs(abs(b["yaw"]) - math.pi / 2) < 1e-4, b
        c0, c1 = _vertex(b["x"] - b["w"] / 2), _vertex(b["x"] + b["w"] / 2)
        r0, r1 = _vertex(b["y"] - b["l"] / 2), _vertex(b["y"] + b["l"] / 2)
        cells |= _rect(range(max(r0, 0), min(r1, 199) + 1), range(max(c0, 0), min(c1, 199) + 1))
    return cells


def _near_pedestrians(boxes: list[dict]) -> set[tuple[int, int]]:
    """Cells within half a diagonal (+ one cell) of a pedestrian centre: where its rotated box may fill."""
    cells: set[tuple[int, int]] = set()
    for b in boxes:
        if b["name"].startswith("human."):
            reach = math.hypot(b["w"], b["l"]) / 2 + 0.5
            cols = range(math.floor((b["x"] - reach + 50) / 0.5), math.ceil((b["x"] + reach + 50) / 0.5) + 1)
            rows = range(math.floor((b["y"] - reach + 50) / 0.5), math.ceil((b["y"] + reach + 50) / 0.5) + 1)
            cells |= _rect(rows, cols)
    return cells


def test_shipped_occupancy_matches_hand_rasterised_boxes():
    """The bundled GT occupancy (npz bundle and reference-layout pickles) against boxes rasterised by hand from
    ``gt_boxes`` of the shipped annotations, so a bug shared by the converter and the sample generator (both
    call ``boxes_occupancy``) is caught."""
    import pickle

    recs = json.loads((SHIPPED / "data_samples_val.json").read_text())
    with np.load(SHIPPED / "eval_bundle" / "planning_gt.npz") as z:
        tokens, occ, occ3 = z["tokens"].tolist(), z["occ"], z["occ_stp3"]
    with open(SHIPPED / "metrics" / "uniad_gt_seg.pkl", "rb") as fh:
        uniad = pickle.load(fh)  # our own shipped file
    with open(SHIPPED / "metrics" / "stp3_gt_seg.pkl", "rb") as fh:
        stp3 = pickle.load(fh)
    assert tokens == [r["token"] for r in recs] == list(uniad) == list(stp3)
    n_cells = n_ped = 0
    for i, r in enumerate(recs):
        for k, boxes in enumerate(r["gt_boxes"]):  # frame 0 = now (pickles only), 1..6 = the future steps
            hand = _hand_vehicle_cells(boxes)
            assert _cells(uniad[r["token"]][0, k]) == hand, (r["token"], k)
            flipped = _cells(stp3[r["token"]][0, k, ::-1, :])  # stored row-flipped, as Agent-Driver's file
            assert hand <= flipped and flipped - hand <= _near_pedestrians(boxes), (r["token"], k)
            if k:
                assert _cells(occ[i, k - 1]) == hand and _cells(occ3[i, k - 1]) == flipped
            n_cells += len(hand)
            n_ped += len(flipped - hand)
    assert n_cells > 1000 and n_ped > 0  # the check covered boxes of both class sets


def test_reference_layout_writer_on_a_hand_placed_box(tmp_path):
    """The generator's reference-layout pickles (``metrics/``) on one hand-placed car and pedestrian."""
    import pickle

    from rbencore_nav.datasets.nuscenes.samples import write_reference_metrics

    # car heading +y, 2 x 4 m at (-5.1, 12.3 + k): x -6.1 / -4.1 -> cols round(87.8) 88 .. round(91.8) 92,
    # y 10.3 + k / 14.3 + k -> rows round(120.6 + 2k) = 121 + 2k .. 129 + 2k;
    # pedestrian 1.5 x 1.5 m at (3, 20): x 2.25 / 3.75 -> cols round(104.5) = 104 .. round(107.5) = 108,
    # y 19.25 / 20.75 -> rows 138 .. 142 (half to even)
    frames = [[{"name": "vehicle.car", "x": -5.1, "y": 12.3 + k, "w": 2.0, "l": 4.0, "yaw": math.pi / 2},
               {"name": "human.pedestrian.adult", "x": 3.0, "y": 20.0, "w": 1.5, "l": 1.5, "yaw": 0.0}]
              for k in range(7)]
    fut = [[0.0, 0.0]] + [[0.0, 2.0 * t] for t in range(1, 7)]
    write_reference_metrics(tmp_path, [{"token": "tok", "ego_fut_traj": fut, "ego_fut_mask": [1] * 6, "gt_boxes": frames}])
    files = {}
    for name in ("gt_traj", "gt_traj_mask", "uniad_gt_seg", "stp3_gt_seg"):
        with open(tmp_path / f"{name}.pkl", "rb") as fh:
            files[name] = pickle.load(fh)
    np.testing.assert_array_equal(files["gt_traj"]["tok"], np.array([fut[1:]]))
    np.testing.assert_array_equal(files["gt_traj_mask"]["tok"], np.ones((1, 6, 2)))
    seg, seg3 = files["uniad_gt_seg"]["tok"], files["stp3_gt_seg"]["tok"]
    assert seg.shape == seg3.shape == (1, 7, 200, 200) and seg.dtype == seg3.dtype == np.uint8
    ped = _rect(range(138, 143), range(104, 109))
    for k in range(7):
        car = _rect(range(121 + 2 * k, 130 + 2 * k), range(88, 93))
        assert _cells(seg[0, k]) == car
        assert _cells(seg3[0, k]) == {(199 - r, c) for r, c in car | ped}  # rows stored flipped


def test_generator_is_deterministic(tmp_path):
    a = make_nuscenes_samples(tmp_path / "a", n_train=2, n_val=2, seed=5)
    b = make_nuscenes_samples(tmp_path / "b", n_train=2, n_val=2, seed=5)
    for name in ("data_samples_train.json", "data_samples_val.json", "split.json"):
        assert (a.root / name).read_bytes() == (b.root / name).read_bytes()
    assert (a.images / f"{a.val_tokens[1]}.jpg").read_bytes() == (b.images / f"{b.val_tokens[1]}.jpg").read_bytes()
    c = make_nuscenes_samples(tmp_path / "c", n_train=2, n_val=2, seed=6)
    assert c.train_tokens != a.train_tokens and a.val_tokens[0] == PAPER_EXAMPLE_TOKEN
    split = json.loads(a.split.read_text())
    assert not set(split["train"]) & set(split["val"])
