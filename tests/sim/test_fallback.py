"""Closed-loop fallbacks are results: plans replaced by constant velocity are counted per planner (JSON and table)
and warned about on the console; pygame / SDL are kept quiet."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Sequence

import numpy as np
import pytest

from rbencore_nav.cli import sim_cmd
from rbencore_nav.cli.main import main
from rbencore_nav.datasets.highway import env as henv
from rbencore_nav.datasets.highway.frames import constant_velocity_plan
from rbencore_nav.sim.closed_loop import fallback_warnings, format_table, run_closed_loop
from rbencore_nav.sim.planners import Planner, PlannerObservation, PlanOutput

pytest.importorskip("highway_env")


class _Flaky(Planner):
    """Tick 0: an unparseable output; tick 1: a non-finite plan; later: constant velocity."""

    name = "flaky"

    def plan_batch(self, observations: Sequence[PlannerObservation]) -> list[PlanOutput]:
        out = []
        for o in observations:
            cv = constant_velocity_plan(o.state.speed, o.state.yaw)
            if o.tick == 0:
                out.append(PlanOutput(np.zeros_like(cv), parse_failed=True))
            elif o.tick == 1:
                out.append(PlanOutput(np.full_like(cv, np.nan)))
            else:
                out.append(PlanOutput(cv))
        return out


def test_fallback_plans_are_counted_per_planner() -> None:
    # 2 episodes x 1.5 s, replanning at t = 0, 0.5, 1.0: 6 plans, of which ticks 0 and 1 fall back (4 plans)
    report = run_closed_loop(_Flaky(), n_episodes=2, seed=3, duration_s=1.5)
    c = report.counts
    assert (c["n_plans"], c["n_parse_failures"], c["n_fallback"]) == (6, 2, 4)
    assert [e.n_fallback for e in report.episodes] == [2, 2]
    assert report.summary["fallback_rate"] == pytest.approx(4 / 6)
    # every plan was effectively constant velocity: the same progress as that planner (25 m/s x 1.5 s)
    assert all(e.progress_m == pytest.approx(37.5, abs=1e-6) for e in report.episodes)
    row = next(ln for ln in format_table([report]).splitlines() if "flaky" in ln)
    assert [c.strip() for c in row.split("│")[9:11]] == ["2/6", "4/6"]
    (line,) = fallback_warnings([report])
    assert "'flaky': 4 of 6 plans" in line and "2 unparseable, 2 non-finite" in line


def test_sim_cli_warns_and_writes_fallback_counts(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(sim_cmd, "_model_planner", lambda run_dir, forced: _Flaky())
    rc = main(["sim", "closed-loop", "--run-dir", "unused", "--episodes", "1", "--duration", "1.0", "--seed", "3",
               "--out", str(tmp_path)])
    cap = capsys.readouterr()
    assert rc == 0
    (rep,) = json.loads((tmp_path / "closed_loop.json").read_text())["reports"]
    assert (rep["counts"]["n_plans"], rep["counts"]["n_fallback"]) == (2, 2)
    assert "warning: planner 'flaky': 2 of 2 plans were replaced by the constant-velocity fallback" in cap.err
    assert "fallback (CV)" in cap.out


def test_no_warning_without_fallbacks(tmp_path, capsys) -> None:
    assert main(["sim", "closed-loop", "--planner", "constant-velocity", "--episodes", "1", "--duration", "0.5",
                 "--out", str(tmp_path)]) == 0
    assert "fallback" not in capsys.readouterr().err


def test_quiet_sdl_replaces_an_unusable_runtime_dir(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("SDL_AUDIODRIVER", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "missing"))
    henv.quiet_sdl()
    private = os.environ["XDG_RUNTIME_DIR"]
    assert private != str(tmp_path / "missing") and stat.S_IMODE(os.stat(private).st_mode) == 0o700
    assert os.environ["SDL_AUDIODRIVER"] == "dummy" and os.environ.get("SDL_VIDEODRIVER") != "dummy"
    loose = tmp_path / "loose"
    loose.mkdir(mode=0o755)
    loose.chmod(0o755)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(loose))  # SDL refuses a folder other users can read
    henv.quiet_sdl()
    assert os.environ["XDG_RUNTIME_DIR"] != str(loose)
    good = tmp_path / "good"
    good.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(good))
    henv.quiet_sdl()
    assert os.environ["XDG_RUNTIME_DIR"] == str(good)
