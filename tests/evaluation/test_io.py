"""Tests for the evaluation loaders and the planning GT bundle."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import PlanningGT, save_planning_bundle
from rbencore_nav.evaluation.predictions import align_planning, load_navitrace_predictions, load_planning_predictions
from rbencore_nav.evaluation.reference_files import load_planning_gt


def _gt_arrays(n=3, seed=0):
    rng = np.random.default_rng(seed)
    tokens = [f"tok{i}" for i in range(n)]
    traj = np.cumsum(rng.normal(0, 1, (n, 6, 2)), axis=1)
    mask = np.ones((n, 6, 2), np.uint8)
    mask[0, 4:] = 0
    occ = np.zeros((n, 6, 200, 200), np.uint8)
    occ[:, :, 10, 20] = 1
    return tokens, traj, mask, occ


def test_bundle_roundtrip(tmp_path):
    tokens, traj, mask, occ = _gt_arrays()
    occ3 = occ.copy()
    occ3[:, :, 5, 5] = 1
    save_planning_bundle(tmp_path / "b", tokens, traj, mask, occ, occ3, meta={"source": "synthetic"})
    info = json.loads((tmp_path / "b" / "bundle.json").read_text())
    assert info["format"] == "rbencore-planning-gt" and info["source"] == "synthetic"
    assert info["counts"] == {"n_tokens": 3, "n_masked_steps": 2, "has_occ_stp3": True}
    for p in (tmp_path / "b", tmp_path / "b" / "planning_gt.npz"):
        gt = load_planning_gt(p)
        assert gt.tokens == tuple(tokens) and gt.source == "bundle"
        np.testing.assert_array_equal(gt.traj, traj)
        np.testing.assert_array_equal(gt.mask, mask)
        np.testing.assert_array_equal(gt.occ, occ)
        np.testing.assert_array_equal(gt.occupancy("vehicle+pedestrian")[0], occ3)
    assert gt.n_masked_steps == 2
    assert not list((tmp_path / "b").glob("*.tmp*"))


def test_bundle_without_stp3_notes_fallback(tmp_path):
    save_planning_bundle(tmp_path, *_gt_arrays())
    occ, note = load_planning_gt(tmp_path).occupancy("vehicle+pedestrian")
    assert note is not None and "vehicle-only" in note
    with pytest.raises(ValueError, match="class set"):
        load_planning_gt(tmp_path).occupancy("people")


@pytest.mark.parametrize(("field", "bad", "match"), [
    ("traj", np.zeros((3, 7, 2)), "'traj' must have shape"),
    ("mask", np.full((3, 6, 2), 2, np.uint8), "'mask'"),
    ("occ", np.zeros((3, 6, 100, 100), np.uint8), "'occ' must have shape"),
])
def test_bundle_rejects_bad_fields(tmp_path, field, bad, match):
    tokens, traj, mask, occ = _gt_arrays()
    arrays = {"traj": traj, "mask": mask, "occ": occ, field: bad}
    with pytest.raises(ValueError, match=match):
        save_planning_bundle(tmp_path, tokens, **arrays)


def test_duplicate_tokens_rejected():
    tokens, traj, mask, occ = _gt_arrays()
    with pytest.raises(ValueError, match="duplicate"):
        PlanningGT(("a", "a", "b"), traj, mask, occ)


def _write_reference(folder, opendrive=False, seven=True):
    tokens, traj, mask, occ = _gt_arrays()
    occ3 = np.zeros_like(occ)
    occ3[:, :, 3, 7] = 1  # stored row 3 -> row 196 in our frame
    gt_traj, gt_mask, seg, seg3 = {}, {}, {}, {}
    for i, t in enumerate(tokens):
        cur = np.zeros((1, 1, 2))
        gt_traj[t] = np.concatenate([cur, traj[i][None]], axis=1) if (seven and i == 1) else traj[i][None]
        gt_mask[t] = mask[i][None]  # (1, 6, 2)
        frames = occ[i][None]
        seg[t] = np.concatenate([np.full((1, 1, 200, 200), 9, np.uint8), frames], axis=1) if i == 2 else frames
        seg3[t] = occ3[i][None]
    names = ("planing_gt_segmentation_val", "vad_gt_seg.pkl") if opendrive else ("uniad_gt_seg.pkl", "stp3_gt_seg.pkl")
    folder.mkdir(parents=True, exist_ok=True)
    for name, obj in (("gt_traj.pkl", gt_traj), ("gt_traj_mask.pkl", gt_mask), (names[0], seg), (names[1], seg3)):
        with open(folder / name, "wb") as fh:
            pickle.dump(obj, fh)
    return tokens, traj, mask, occ


@pytest.mark.parametrize("opendrive", [False, True])
def test_reference_folder(tmp_path, opendrive):
    tokens, traj, mask, occ = _write_reference(tmp_path / "ref", opendrive=opendrive)
    with pytest.raises(PermissionError, match="arbitrary code"):
        load_planning_gt(tmp_path / "ref")
    gt = load_planning_gt(tmp_path / "ref", allow_pickle=True)
    assert gt.source == ("opendrivevla" if opendrive else "agent-driver")
    assert gt.tokens == tuple(tokens)
    np.testing.assert_array_equal(gt.traj, traj)  # 7-step GT of tok1 lost its current step
    np.testing.assert_array_equal(gt.mask, mask)
    np.testing.assert_array_equal(gt.occ, occ)  # (1,7,200,200) seg of tok2 -> frames 1..6
    assert gt.occ_stp3[0, 0, 196, 7] == 1 and gt.occ_stp3[0, 0, 3, 7] == 0
    notes = " ".join(gt.notes)
    assert "1 token(s) with 7 steps" in notes and "flipped on the row axis" in notes


def test_reference_bad_shape_names_token(tmp_path):
    _write_reference(tmp_path)
    with open(tmp_path / "gt_traj.pkl", "rb") as fh:
        d = pickle.load(fh)
    d["tok0"] = np.zeros((1, 5, 2))
    with open(tmp_path / "gt_traj.pkl", "wb") as fh:
        pickle.dump(d, fh)
    with pytest.raises(ValueError, match="tok0"):
        load_planning_gt(tmp_path, allow_pickle=True)


def test_reference_mask_variants():
    from rbencore_nav.evaluation.reference_files import reference_mask

    m, d = reference_mask(np.arange(14) % 2, "x")
    assert d == 1 and m.shape == (6, 2) and m[0].tolist() == [0, 1]
    m, d = reference_mask([1, 1, 1, 0, 0, 0], "x")
    assert d == 0 and m[:, 0].tolist() == [1, 1, 1, 0, 0, 0] and (m[:, 0] == m[:, 1]).all()
    with pytest.raises(ValueError, match="12"):
        reference_mask(np.ones(10), "x")


def test_no_gt_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="no planning GT"):
        load_planning_gt(tmp_path)


def test_predictions_json_pickle_jsonl(tmp_path):
    tokens, traj, _, _ = _gt_arrays()
    (tmp_path / "p.json").write_text(json.dumps({t: traj[i].tolist() for i, t in enumerate(tokens)}))
    p = load_planning_predictions(tmp_path / "p.json")
    np.testing.assert_array_equal(p.trajectories["tok1"], traj[1])
    with open(tmp_path / "p.pkl", "wb") as fh:
        pickle.dump({f"{t}_trajectory": traj[i][None] for i, t in enumerate(tokens)}, fh)
    with pytest.raises(PermissionError, match=r"p\.pkl is a pickle; unpickling can execute arbitrary code"):
        load_planning_predictions(tmp_path / "p.pkl")
    p = load_planning_predictions(tmp_path / "p.pkl", allow_pickle=True)
    assert set(p.trajectories) == set(tokens) and "_trajectory" in p.notes[0]
    rows = [{"token": "tok0", "trajectory": traj[0].tolist(), "parse_failed": False},
            {"sample_id": "tok1", "trajectory": None, "parse_failed": True, "error": "no waypoints"},
            {"token": "tok2", "trajectory": [[0, 0]] * 5 + [[float("nan"), 1]], "parse_failed": False}]
    (tmp_path / "p.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    p = load_planning_predictions(tmp_path / "p.jsonl")
    assert list(p.trajectories) == ["tok0"]
    assert p.invalid == {"tok1": "parse_failed: no waypoints", "tok2": "non-finite waypoint"}


@pytest.mark.parametrize("bad", [[[0, 0]] * 7, [[0, 0, 0]] * 4, [1, 2, 3]])
def test_prediction_bad_shape_names_token(tmp_path, bad):
    (tmp_path / "p.json").write_text(json.dumps({"tokA": [[0, 0]] * 6, "tokB": bad}))
    with pytest.raises(ValueError, match="tokB"):
        load_planning_predictions(tmp_path / "p.json")


def test_prediction_duplicate_and_unknown_format(tmp_path):
    (tmp_path / "p.jsonl").write_text('{"token": "a", "trajectory": null}\n{"token": "a", "trajectory": null}\n')
    with pytest.raises(ValueError, match="row 2: duplicate"):
        load_planning_predictions(tmp_path / "p.jsonl")
    (tmp_path / "p.txt").write_text("{}")
    with pytest.raises(ValueError, match="unknown prediction format"):
        load_planning_predictions(tmp_path / "p.txt")


def test_align_missing_and_extra(tmp_path):
    tokens, traj, mask, occ = _gt_arrays(n=8)
    gt = PlanningGT(tuple(tokens), traj, mask, occ)
    preds = {t: traj[i].tolist() for i, t in enumerate(tokens) if i % 4}
    preds["ghost"] = traj[0].tolist()
    (tmp_path / "p.json").write_text(json.dumps(preds))
    p = load_planning_predictions(tmp_path / "p.json")
    with pytest.raises(ValueError, match=r"2 of 8 GT tokens have no prediction \(first: \['tok0', 'tok4'\]\)"):
        align_planning(gt, p)
    al = align_planning(gt, p, allow_missing=True)
    assert al.missing == ("tok0", "tok4") and al.extra == ("ghost",)
    assert al.index.tolist() == [1, 2, 3, 5, 6, 7]
    np.testing.assert_array_equal(al.pred, traj[al.index])


def test_navitrace_predictions(tmp_path):
    def parse(text):
        if "[" not in text:
            raise ValueError("no list")
        return json.loads(text)

    rows = [{"sample_id": "s1", "embodiment": "Human", "trace": [[0.5, 0.95], [0.5, 0.5]]},
            {"sample_id": "s1", "embodiment": "Bicycle", "text": "go [[0.1, 0.9], [0.2, 0.8]]"[3:]},
            {"sample_id": "s2", "embodiment": "Human", "text": "I cannot"},
            {"sample_id": "s3", "embodiment": "Human", "trace": []},
            {"sample_id": "s4", "embodiment": "Human", "trace": [1, 2, 3]}]
    (tmp_path / "n.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    got = load_navitrace_predictions(tmp_path / "n.jsonl", parse=parse)
    np.testing.assert_array_equal(got[("s1", "Human")].trace, [[0.5, 0.95], [0.5, 0.5]])
    np.testing.assert_array_equal(got[("s1", "Bicycle")].trace, [[0.1, 0.9], [0.2, 0.8]])
    assert got[("s2", "Human")].trace is None and "unparseable" in got[("s2", "Human")].error
    assert got[("s3", "Human")].error == "empty trace"
    assert "(n, 2)" in got[("s4", "Human")].error
    raw = load_navitrace_predictions(tmp_path / "n.jsonl")
    assert raw[("s2", "Human")].text == "I cannot" and raw[("s2", "Human")].error is None
    assert raw[("s2", "Human")].trace is None
    (tmp_path / "d.jsonl").write_text('{"sample_id": "s1", "trace": []}\n')
    with pytest.raises(ValueError, match="row 1 needs"):
        load_navitrace_predictions(tmp_path / "d.jsonl")
