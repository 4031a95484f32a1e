"""Tests for loading planning GT from reference pickles (:mod:`rbencore_nav.evaluation.reference_files`)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from rbencore_nav.evaluation.reference_files import load_planning_gt


def _write_reference(gt_arrays, folder, opendrive=False, seven=True):
    tokens, traj, mask, occ = gt_arrays()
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
def test_reference_folder(tmp_path, opendrive, gt_arrays):
    tokens, traj, mask, occ = _write_reference(gt_arrays, tmp_path / "ref", opendrive=opendrive)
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


def test_reference_bad_shape_names_token(tmp_path, gt_arrays):
    _write_reference(gt_arrays, tmp_path)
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
