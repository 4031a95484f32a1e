"""Tests for the planning GT bundle (:mod:`rbencore_nav.evaluation.gt_bundle`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import PlanningGT, save_planning_bundle
from rbencore_nav.evaluation.reference_files import load_planning_gt


def test_bundle_roundtrip(tmp_path, gt_arrays):
    tokens, traj, mask, occ = gt_arrays()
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


def test_bundle_without_stp3_notes_fallback(tmp_path, gt_arrays):
    save_planning_bundle(tmp_path, *gt_arrays())
    occ, note = load_planning_gt(tmp_path).occupancy("vehicle+pedestrian")
    assert note is not None and "vehicle-only" in note
    with pytest.raises(ValueError, match="class set"):
        load_planning_gt(tmp_path).occupancy("people")


@pytest.mark.parametrize(("field", "bad", "match"), [
    ("traj", np.zeros((3, 7, 2)), "'traj' must have shape"),
    ("mask", np.full((3, 6, 2), 2, np.uint8), "'mask'"),
    ("occ", np.zeros((3, 6, 100, 100), np.uint8), "'occ' must have shape"),
])
def test_bundle_rejects_bad_fields(tmp_path, field, bad, match, gt_arrays):
    tokens, traj, mask, occ = gt_arrays()
    arrays = {"traj": traj, "mask": mask, "occ": occ, field: bad}
    with pytest.raises(ValueError, match=match):
        save_planning_bundle(tmp_path, tokens, **arrays)


def test_duplicate_tokens_rejected(gt_arrays):
    tokens, traj, mask, occ = gt_arrays()
    with pytest.raises(ValueError, match="duplicate"):
        PlanningGT(("a", "a", "b"), traj, mask, occ)
