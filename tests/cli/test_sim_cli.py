"""CLI: ``sim closed-loop`` and ``convert highway`` end to end, in process."""

from __future__ import annotations

import argparse
import json

import pytest

from rbencore_nav.cli import convert_highway
from rbencore_nav.cli.main import main

pytest.importorskip("highway_env")


def test_sim_closed_loop_cli(tmp_path, capsys):
    rc = main(["sim", "closed-loop", "--planner", "constant-velocity", "--planner", "expert", "--episodes", "1",
               "--duration", "1.5", "--seed", "3", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads((tmp_path / "closed_loop.json").read_text())
    assert [r["planner"] for r in out["reports"]] == ["constant-velocity", "expert"]
    assert out["env"]["config_hash"] and out["reports"][0]["counts"]["n_episodes"] == 1
    assert "closed loop" in capsys.readouterr().out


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
    assert report["n_demos"] == 6 and report["n_val"] == 3
    assert "mission_goal" in capsys.readouterr().out


def test_convert_highway_via_dispatcher(tmp_path):
    rc = main(["convert", "highway", "--out", str(tmp_path), "--episodes", "1", "--steps", "2", "--workers", "1"])
    assert rc == 0 and (tmp_path / "demos.jsonl").is_file()
