"""The ``--allow-pickle`` gate through the CLI: refused with exit 2 and the message, before anything is unpickled.

A pickle whose unpickling creates a sentinel file makes "before unpickling" observable: without the flag the
sentinel must not appear; with the flag it does (so the check would notice an unpickle).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest

SAMPLES = Path(__file__).resolve().parents[2] / "rbencore_nav" / "data" / "samples" / "nuscenes"
REFUSAL = "{path} is a pickle; unpickling can execute arbitrary code. Pass allow_pickle=True (CLI: --allow-pickle) " \
          "only for files you trust."


class _TouchOnLoad:
    """Unpickles to ``open(path, "w")``: loading it creates ``path``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return open, (str(self.path), "w")


@pytest.fixture
def trap(tmp_path: Path) -> tuple[Path, Path]:
    sentinel = tmp_path / "UNPICKLED"
    path = tmp_path / "pred.pkl"
    path.write_bytes(pickle.dumps(_TouchOnLoad(sentinel)))
    return path, sentinel


def test_eval_refuses_the_bundled_reference_pickles(cli, tmp_path: Path) -> None:
    res = cli("eval", "--metric", "uniad", "--pred", SAMPLES / "preds" / "constant_velocity.json",
              "--gt", SAMPLES / "metrics", "--out", tmp_path / "out")
    assert res.rc == 2
    assert res.err == f"rbencore-nav eval: error: {REFUSAL.format(path=SAMPLES / 'metrics' / 'gt_traj.pkl')}\n"
    assert res.out == "" and not (tmp_path / "out").exists()  # no table, nothing written
    ok = cli("eval", "--metric", "uniad", "--pred", SAMPLES / "preds" / "constant_velocity.json",
             "--gt", SAMPLES / "metrics", "--allow-pickle", "--out", tmp_path / "out")
    assert ok.rc == 0 and json.loads((tmp_path / "out" / "summary.json").read_text())["results"][0]["counts"][
        "n_valid"] == 8


def test_eval_refuses_a_prediction_pickle_before_unpickling_it(cli, trap: tuple[Path, Path]) -> None:
    pred, sentinel = trap
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", SAMPLES / "eval_bundle")
    assert res.rc == 2 and res.err == f"rbencore-nav eval: error: {REFUSAL.format(path=pred)}\n"
    assert not sentinel.exists()
    # the same file with --allow-pickle is unpickled (the sentinel appears) and then refused as not a mapping
    res = cli("eval", "--metric", "uniad", "--pred", pred, "--gt", SAMPLES / "eval_bundle", "--allow-pickle")
    assert sentinel.exists()
    assert res.rc == 2 and res.err.startswith(f"rbencore-nav eval: error: {pred}")


def test_eval_refuses_a_reference_gt_pickle_before_unpickling_it(cli, tmp_path: Path,
                                                                  trap: tuple[Path, Path]) -> None:
    pred, sentinel = trap
    gt = tmp_path / "gt"
    gt.mkdir()
    for name in ("gt_traj.pkl", "gt_traj_mask.pkl", "uniad_gt_seg.pkl"):
        (gt / name).write_bytes(pred.read_bytes())
    res = cli("eval", "--metric", "uniad", "--pred", SAMPLES / "preds" / "constant_velocity.json", "--gt", gt)
    assert res.rc == 2 and res.err == f"rbencore-nav eval: error: {REFUSAL.format(path=gt / 'gt_traj.pkl')}\n"
    assert not sentinel.exists()


def test_plot_bev_refuses_pickles(cli, tmp_path: Path, trap: tuple[Path, Path]) -> None:
    pred, sentinel = trap
    res = cli("plot", "bev", "--gt", SAMPLES / "metrics", "--out", tmp_path / "plots")
    assert res.rc == 2
    assert res.err == f"rbencore-nav plot: error: {REFUSAL.format(path=SAMPLES / 'metrics' / 'gt_traj.pkl')}\n"
    res = cli("plot", "bev", "--gt", SAMPLES / "eval_bundle", "--pred", f"m={pred}", "--out", tmp_path / "plots")
    assert res.rc == 2 and res.err == f"rbencore-nav plot: error: {REFUSAL.format(path=pred)}\n"
    assert not sentinel.exists() and not list((tmp_path / "plots").glob("*.png"))
