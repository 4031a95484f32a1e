"""Tests for prediction loading and alignment (:mod:`rbencore_nav.evaluation.predictions`)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import PlanningGT
from rbencore_nav.evaluation.predictions import align_planning, load_navitrace_predictions, load_planning_predictions


def test_predictions_json_pickle_jsonl(tmp_path, gt_arrays):
    tokens, traj, _, _ = gt_arrays()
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


def test_align_missing_and_extra(tmp_path, gt_arrays):
    tokens, traj, mask, occ = gt_arrays(n=8)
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
