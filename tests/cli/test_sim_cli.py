"""CLI: ``sim closed-loop`` and ``convert highway`` end to end, in process."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from rbencore_nav.cli.convert import highway as convert_highway
from rbencore_nav.cli.main import main

pytest.importorskip("highway_env")


def test_sim_closed_loop_cli(tmp_path, capsys):
    rc = main(["sim", "closed-loop", "--planner", "constant-velocity", "--planner", "expert", "--episodes", "2",
               "--duration", "1.5", "--seed", "3", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "closed_loop.json").read_text())
    assert out["config"] == {"planners": ["constant-velocity", "expert"], "episodes": 2, "duration_s": 1.5,
                             "seed": 3, "env_id": "highway-fast-v0"}
    cv, expert = out["reports"]
    assert (cv["planner"], expert["planner"]) == ("constant-velocity", "expert")
    # Replanning every 0.5 s over 1.5 s: plans at t = 0, 0.5, 1.0 -> 3 per episode, 6 in all, for both planners.
    for r in (cv, expert):
        assert r["counts"]["n_episodes"] == 2 and r["counts"]["n_plans"] == 6 and len(r["episodes"]) == 2
        assert r["counts"]["n_parse_failures"] == 0
    # Constant velocity from highway-env's ego start speed (25 m/s, straight lane): it keeps 25 m/s, so
    # progress = 25 m/s x 1.5 s = 37.5 m, mean speed 25 m/s, zero jerk; with nothing in the way in 1.5 s on
    # seed 3 both episodes survive the full 1.5 s.
    assert cv["counts"]["n_crashed"] == 0 and cv["counts"]["n_offroad"] == 0
    for ep in cv["episodes"]:
        assert ep["progress_m"] == pytest.approx(37.5, abs=1e-6) and ep["mean_speed"] == pytest.approx(25.0, abs=1e-9)
        assert ep["mean_abs_jerk"] == pytest.approx(0.0, abs=1e-9) and ep["survival_s"] == pytest.approx(1.5)
        assert ep["n_plans"] == 3 and not ep["crashed"]
    assert cv["summary"]["progress_m"] == pytest.approx(37.5, abs=1e-6) and cv["summary"]["crash_rate"] == 0.0
    # The IDM expert on the same seed: no crash either (observed on highway-env 1.12.1), so it survives 1.5 s
    # and, slowing for traffic, never exceeds the constant-velocity progress.
    assert expert["counts"]["n_crashed"] == 0
    assert all(ep["survival_s"] == pytest.approx(1.5) and ep["progress_m"] <= 37.5 + 1e-6
               for ep in expert["episodes"])
    table = capsys.readouterr().out
    assert "closed loop" in table
    row = next(ln for ln in table.splitlines() if "constant-velocity" in ln)
    assert [c.strip() for c in row.split("│")[1:8]] == ["constant-velocity", "2", "0.0", "0.0", "1.5", "37.5", "25.0"]


def test_sim_run_dir_missing_is_a_clear_error(tmp_path, capsys):
    code = main(["sim", "closed-loop", "--run-dir", str(tmp_path / "nope"), "--episodes", "1", "--out", str(tmp_path)])
    assert code == 2
    assert "nope" in capsys.readouterr().err


def test_sim_without_subcommand_and_help(capsys):
    assert main(["sim"]) == 2  # a usage error: exit 2 with one line on stderr (was SystemExit -> exit 1)
    assert "rbencore-nav sim: error: usage: rbencore-nav sim closed-loop" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["sim", "closed-loop", "--help"])
    assert exc.value.code == 0


def test_convert_highway_module(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    convert_highway.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--episodes", "2", "--steps", "3", "--seed", "1",
                              "--workers", "1"])
    assert convert_highway.run(args) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    # 2 episodes x 3 steps; --dev-fraction 0.2 of 2 episodes rounds to 0, raised to 1: the last episode is dev
    assert (report["n_demos"], report["n_train"], report["n_dev"], report["n_test"], report["n_episodes"]) == \
        (6, 3, 3, 0, 2)
    assert "mission_goal" in capsys.readouterr().out
    rows = [json.loads(x) for x in (tmp_path / "demos.jsonl").read_text().splitlines()]
    assert [(r["meta"]["episode"], r["meta"]["step"], r["meta"]["split"]) for r in rows] == [
        (0, 0, "train"), (0, 1, "train"), (0, 2, "train"), (1, 0, "dev"), (1, 1, "dev"), (1, 2, "dev")]
    assert [r["id"] for r in rows] == [f"hw1-e{e:05d}-t{t:03d}" for e in (0, 1) for t in range(3)]
    # Step 0 of an episode: highway-env starts the ego at 25 m/s on a straight lane and the history before t = 0
    # is the constant-velocity back-extrapolation: 25 m/s x 0.5 s = 12.5 m per 0.5 s step (prompt units).
    for r in (rows[0], rows[3]):
        assert r["meta"]["ego_state"]["speed"] == 25.0
        assert " - Velocity (vx,vy): (0.00,12.50)" in r["context"]["text"]
        assert ("Historical Trajectory (last 2 seconds): [(0.0,-50.0), (0.0,-37.5), (0.0,-25.0), "
                "(0.0,-12.5)]") in r["context"]["text"]
    # the eval bundle holds the held-out (dev + test) demonstrations, read with plain numpy
    with np.load(tmp_path / "eval_bundle" / "planning_gt.npz") as z:
        assert z["tokens"].tolist() == [r["id"] for r in rows[3:]]
        np.testing.assert_array_equal(z["traj"], np.array([r["action"] for r in rows[3:]]))
        assert z["occ"].shape == (3, 6, 200, 200) and set(np.unique(z["occ"]).tolist()) <= {0, 1}


def test_convert_highway_via_dispatcher(tmp_path, capsys):
    rc = main(["convert", "highway", "--out", str(tmp_path / "a"), "--episodes", "3", "--steps", "2", "--workers", "1", "--seed", "1",
               "--dev-fraction", "0.34", "--test-fraction", "0.34"])
    assert rc == 0
    rows = [json.loads(x) for x in (tmp_path / "a" / "demos.jsonl").read_text().splitlines()]
    # episodes by split: the last one is test, the one before dev, the first train
    assert [(r["meta"]["episode"], r["meta"]["split"]) for r in rows] == [
        (0, "train"), (0, "train"), (1, "dev"), (1, "dev"), (2, "test"), (2, "test")]
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert (report["n_demos"], report["n_dev"], report["n_test"]) == (6, 2, 2) and report["bundle"]
    # a single episode cannot hold a held-out episode and a training one: refused before any work (exit 2)
    capsys.readouterr()
    rc = main(["convert", "highway", "--out", str(tmp_path / "b"), "--episodes", "1", "--steps", "2", "--workers", "1"])
    assert rc == 2 and not (tmp_path / "b").exists()
    assert "record at least 2 episodes" in capsys.readouterr().err
