"""`rbencore-nav demo` end to end on a minute-sized configuration (highway data, tiny model, closed loop)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rbencore_nav.cli.main import main

SMOKE = ["data.highway_episodes=2", "data.highway_steps=3", "data.highway_val_fraction=0.5", "data.max_train=3",
         "data.max_val=2", "warmstart.m=2", "train.max_steps=2", "train.batch_size=2", "refine.k=2",
         "refine.max_new_tokens=12", "predict.max_new_tokens=24", "predict.batch_size=2",
         "closed_loop.episodes=1", "closed_loop.duration_s=1"]


@pytest.mark.slow
def test_demo_runs_every_stage_and_writes_the_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), *[x for o in SMOKE for x in ("--set", o)]]
    assert main(argv) == 0
    text = capsys.readouterr().out
    for name in ("No reasoning", "All primitives", "Random primitives", "R&B-EnCoRe", "Constant velocity",
                 "Weather", "warmstart 1-d", "does not out-drive constant velocity"):
        assert name in text
    s = json.loads((out / "summary.json").read_text())
    assert set(s["methods"]) == {"No reasoning", "All primitives", "Random primitives", "R&B-EnCoRe",
                                 "R&B-EnCoRe, action forcing", "Constant velocity"}
    for m in s["methods"].values():
        assert m["eval"]["n_samples"] == 2 and set(m["eval"]["uniad"]["l2"]) == {"1s", "2s", "3s", "avg"}
    assert set(s["closed_loop"]) == {"Expert", "Constant velocity", "R&B-EnCoRe"}
    assert {"warmstart", "refine", "bootstrap", "baseline noreason", "baseline all"} <= set(s["timings_s"])
    assert [r["primitive"] for r in s["primitive_frequency"]][-1] == "Weather"
    assert (out / "primitive_frequency.png").stat().st_size > 1000
    # re-running skips every finished training stage
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/stage.json")}
    assert main(argv + ["--no-closed-loop"]) == 0
    assert stamps == {p: p.stat().st_mtime_ns for p in out.glob("*/stage.json")}


def test_constant_velocity_from_ego_state_or_history() -> None:
    import numpy as np

    from rbencore_nav.core.records import Context, Demonstration
    from rbencore_nav.recipe.demo import constant_velocity_predictions

    action = np.zeros((6, 2))
    sim = Demonstration("a", "driving", Context(), action, meta={"ego_state": {"speed": 10.0, "yaw": 0.0}})
    hist = Demonstration("b", "driving", Context(text="Historical Trajectory (last 2 seconds): [(-0.40,-8.00), "
                                                      "(-0.30,-6.00), (-0.20,-4.00), (-0.10,-2.00)]"), action)
    out = constant_velocity_predictions([sim, hist])
    assert np.allclose(out["a"], [[0, 5 * k] for k in range(1, 7)])
    assert np.allclose(out["b"], [[0.1 * k, 2 * k] for k in range(1, 7)])
    with pytest.raises(ValueError, match="demonstration 'c'"):
        constant_velocity_predictions([Demonstration("c", "driving", Context(text="no history"), action)])
