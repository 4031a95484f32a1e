"""``run_study`` / ``rbencore-nav ablate`` on the tiny recipe: cells, shared warm start, resume, change detection.

One K study (K in {1, 2}, seeds {0, 1}) is run once per module; the other tests re-run it or change one input and
count which cells were reused (every step skipped) and which ran again.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest

from rbencore_nav.cli.main import main
from rbencore_nav.recipe.study import (
    check_values,
    field_value,
    fit_study,
    plan_cells,
    run_study,
    tidy_rows,
    value_config,
    warm_depends_on,
)

KS = [1, 2]
SEEDS = (0, 1)
REPO = Path(__file__).resolve().parents[2]
TINY_OVERRIDES = ["data.max_train=4", "data.max_val=3", "warmstart.m=2", "train.max_steps=3", "train.batch_size=4",
                  "train.time_budget_s=0", "refine.k=3", "refine.max_new_tokens=24", "predict.max_new_tokens=32",
                  "predict.batch_size=4"]  # the session recipe of conftest.py


@pytest.fixture(scope="module")
def abl_cfg(tiny_cfg):
    """The session recipe with one 2-sequence optimizer step per stage and short posterior samples."""
    return dataclasses.replace(tiny_cfg, train=dataclasses.replace(tiny_cfg.train, max_steps=1, batch_size=2),
                               refine=dataclasses.replace(tiny_cfg.refine, max_new_tokens=12))


@pytest.fixture(scope="module")
def k_study(abl_cfg, tiny_recipe: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("ablate_k")
    report = run_study(abl_cfg, out, param="refine.k", values=KS, seeds=SEEDS, data_root=tiny_recipe["root"],
                       n_boot=0, figures=False)
    return {"out": out, "report": report}


def _strict_load(path: Path) -> dict:
    def refuse(token: str) -> float:
        raise AssertionError(f"{path} holds a bare {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_cells_share_one_warm_start_and_baselines_reuse_it(k_study: dict, tiny_recipe: dict) -> None:
    out, report = k_study["out"], k_study["report"]
    assert [(c["value"], c["seed"]) for c in report.cells] == [(1, 0), (2, 0), (1, 1), (2, 1)]
    assert sorted(p.name for p in (out / "warmstart").iterdir()) == ["shared"]
    assert {c["warm_dir"] for c in report.cells} == {str(out / "warmstart" / "shared")}
    assert report.n_reused == 0
    n_train = len(tiny_recipe["data"].train)
    for c in report.cells:
        refine = json.loads((Path(c["dir"]) / "refine" / "stage.json").read_text())
        assert refine["k"] == c["value"] and refine["config"]["recipe"]["seed"] == c["seed"]
        rows = (Path(c["dir"]) / "refine" / "refined.jsonl").read_text().splitlines()
        assert len(rows) == n_train and all(len(json.loads(r)["candidates"]) == c["value"] for r in rows)
        assert c["config"]["refine"]["k"] == c["value"] and c["config"]["seed"] == c["seed"]
        assert c["counts"]["n_samples"] == 3 and c["n_refined"] == n_train
    # the random-primitives baseline is the shared warm start itself: no second warm start was trained
    assert "Random primitives" in report.baselines and not (out / "baselines" / "warmstart").exists()
    assert {"No reasoning", "All primitives", "Constant velocity"} <= set(report.baselines)
    assert report.fit is not None and not report.fit_ok and "few_k" in report.fit["degenerate"]


def test_tidy_csv_and_strict_json(k_study: dict) -> None:
    out, report = k_study["out"], k_study["report"]
    with open(out / "ablation.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:4] == ["param", "value", "K", "seed"]
    assert {"metric", "y", "unit", "n_fallback", "n_invalid", "reused", "cell"} <= set(rows[0])
    metrics = list(report.cells[0]["metrics"])
    assert "uniad.collision.avg" in metrics and "stp3.l2.avg" in metrics
    per_cell = len(metrics) + len(report.cells[0]["refined_freq"]) + 2  # + mean_ess, mean_tokens
    assert len(rows) == len(report.cells) * per_cell
    col = [r for r in rows if r["metric"] == "uniad.collision.avg"]
    assert [(int(r["K"]), int(r["seed"])) for r in col] == [(1, 0), (2, 0), (1, 1), (2, 1)]
    assert all(r["unit"] == "percent" for r in col)
    saved = _strict_load(out / "ablation.json")
    assert saved["counts"] == {"n_cells": 4, "n_reused": 0, "n_run": 4}
    assert saved["env"]["versions"]["numpy"] and "git_sha" in saved["env"]
    assert saved["cells"][0]["config"]["refine"]["k"] == 1 and saved["seeds"] == list(SEEDS)
    assert set(saved["cells"][0]["counts"]) >= {"n_valid", "n_invalid", "n_fallback"}


def test_rerun_reuses_every_cell(k_study: dict, abl_cfg, tiny_recipe: dict) -> None:
    again = run_study(abl_cfg, k_study["out"], param="refine.k", values=KS, seeds=SEEDS,
                      data_root=tiny_recipe["root"], n_boot=0, baselines=False, figures=False)
    assert again.n_reused == 4 and all(c["reused"] for c in again.cells)
    assert [c["metrics"] for c in again.cells] == [c["metrics"] for c in k_study["report"].cells]


def test_changed_value_reruns_only_its_cells(k_study: dict, abl_cfg, tiny_recipe: dict) -> None:
    rep = run_study(abl_cfg, k_study["out"], param="refine.k", values=[1, 3], seeds=(0,),
                    data_root=tiny_recipe["root"], n_boot=0, baselines=False, figures=False)
    assert {(c["value"], c["seed"]): c["reused"] for c in rep.cells} == {(1, 0): True, (3, 0): False}


def test_cli_ablate_resumes_and_exits_1_on_a_degenerate_fit(k_study: dict, tiny_recipe: dict, capsys) -> None:
    sets = [x for o in [*TINY_OVERRIDES, "train.max_steps=1", "train.batch_size=2", "refine.max_new_tokens=12"]
            for x in ("--set", o)]
    rc = main(["ablate", "--config", str(REPO / "configs" / "tiny_driving.yaml"), *sets, "--param", "refine.k",
               "--values", "1,2", "--seeds", "0,1", "--n-boot", "0", "--no-baselines", "--data-root",
               str(tiny_recipe["root"]), "--out", str(k_study["out"])])
    cap = capsys.readouterr()
    assert rc == 1 and "4 cells: 4 reused, 0 run" in cap.out and "few_k" in cap.err
    assert "wrote " + str(k_study["out"] / "metrics_vs_K.png") in cap.out
    rows = [[c.strip() for c in ln.replace("┃", "│").split("│")[1:-1]] for ln in cap.out.splitlines()
            if ln[:1] in "│┃"]  # the table's header row, then one row per cell
    assert math.isfinite(float(rows[1][rows[0].index("uniad.l2.avg")]))  # the first cell's uniad.l2.avg


def test_changed_refine_input_reruns_cells_but_not_the_warm_start(k_study: dict, abl_cfg, tiny_recipe: dict
                                                                    ) -> None:
    out = k_study["out"]
    kw = {"param": "refine.k", "values": [1], "seeds": (0,), "data_root": tiny_recipe["root"], "n_boot": 0,
          "baselines": False, "figures": False}
    warm = (out / "warmstart" / "shared" / "stage.json").stat().st_mtime_ns
    changed = dataclasses.replace(abl_cfg, refine=dataclasses.replace(abl_cfg.refine, max_new_tokens=10))
    rep = run_study(changed, out, **kw)
    assert rep.n_reused == 0 and rep.cells[0]["config"]["refine"]["max_new_tokens"] == 10
    assert (out / "warmstart" / "shared" / "stage.json").stat().st_mtime_ns == warm  # the warm start was kept
    with pytest.raises(ValueError, match="another config"):
        run_study(abl_cfg, out, **kw, overwrite=False)


def test_plan_cells_protocols() -> None:
    seeds = plan_cells("refine.seed", [0, 1, 2], [0], warm_per_value=False)
    assert [(c.name, c.seed, c.warm) for c in seeds] == [("refine_seed0_s0", 0, "shared"),
                                                         ("refine_seed1_s1", 1, "shared"),
                                                         ("refine_seed2_s2", 2, "shared")]
    d = plan_cells("warmstart.d", [0.1, 0.5], [0, 1], warm_per_value=True)
    assert [(c.name, c.warm) for c in d] == [("d0.1_s0", "d0.1"), ("d0.5_s0", "d0.5"), ("d0.1_s1", "d0.1"),
                                             ("d0.5_s1", "d0.5")]
    per_seed = plan_cells("refine.k", [4], [0, 1], warm_per_value=False, warm_per_seed=True)
    assert [c.warm for c in per_seed] == ["shared_s0", "shared_s1"]


def test_warm_start_per_value_exactly_for_the_fields_it_is_trained_from() -> None:
    assert [warm_depends_on(p) for p in ("warmstart.d", "train.lr", "model.lora_r", "data.max_train", "seed")] == [
        True] * 5
    # pretrain shapes only the base checkpoint, which the study builds once; refine / predict come after the warm start
    assert [warm_depends_on(p) for p in ("pretrain.steps", "refine.k", "refine.seed", "predict.batch_size")] == [
        False] * 4


def test_values_are_read_as_the_config_resolver_reads_them(tiny_cfg) -> None:
    assert check_values(tiny_cfg, "refine.k", ["2", 4]) == [2, 4]
    for base_field in ("pretrain.steps", "model.tiny_hidden", "model.base_path"):  # the base is built once
        with pytest.raises(ValueError, match=f"ablation of {base_field}: a study builds its base checkpoint once"):
            check_values(tiny_cfg, base_field, [1, 2])
    assert check_values(tiny_cfg, "refine.temperature", ["0.7", 1]) == [0.7, 1.0]
    assert check_values(tiny_cfg, "warmstart.shuffle", ["true", "no"]) == [True, False]
    assert check_values(tiny_cfg, "warmstart.shuffle", [True, False]) == [True, False]
    assert check_values(tiny_cfg, "refine.seed", ["3", 0]) == [3, 0]
    assert field_value(tiny_cfg, "refine.k") == 3
    assert value_config(tiny_cfg, "warmstart.d", "0.3").warmstart.d == 0.3 and tiny_cfg.warmstart.d == 0.5
    assert value_config(tiny_cfg, "seed", 7).seed == 7 and value_config(tiny_cfg, "refine.seed", 7).seed == 7


# one value per field kind the study sweeps, and what the resolver says of it (the same words from --set)
REFUSED = {"warmstart.shuffle=1": "expected true or false, got the integer 1",
           "warmstart.shuffle=0": "expected true or false, got the integer 0",
           "refine.k=2.0": "expected an integer, got the number 2.0", "refine.k=0": "must be >= 1, got 0",
           "warmstart.d=1.5": "must be in [0.0, 1.0], got 1.5",
           "refine.temperature=.inf": "expected a finite number, got inf",
           "refine.temperature=inf": "expected a number, got the string 'inf' (numbers are written without quotes)"}


@pytest.mark.parametrize("setting", list(REFUSED))
def test_a_study_value_is_refused_exactly_as_set_refuses_it(tiny_cfg, setting: str) -> None:
    from rbencore_nav.recipe.config import ConfigError, load_config

    key, text = setting.split("=")
    with pytest.raises(ConfigError) as by_set:
        load_config(None, [setting])
    with pytest.raises(ConfigError) as by_study:
        check_values(tiny_cfg, key, [text])
    assert str(by_set.value) == f"--set {setting}: {key}: {REFUSED[setting]}"
    assert str(by_study.value) == f"ablation {setting}: {key}: {REFUSED[setting]}"


@pytest.mark.parametrize(("param", "values", "exc", "match"), [
    ("refine.nope", [1], KeyError, "no config field 'nope'"),
    ("refine.k", [0, 2], ValueError, "refine.k: must be >= 1, got 0"),
    ("refine.k", [2.5], ValueError, "refine.k: expected an integer, got the number 2.5"),
    ("refine.k", [2, 2], ValueError, "duplicate"),
    ("refine.k", ["2", 2], ValueError, "duplicate"),
    ("warmstart.d", [1.5], ValueError, r"warmstart.d: must be in \[0.0, 1.0\], got 1.5"),
    ("refine.seed", [-1], ValueError, "seed: must be >= 0, got -1"),
    ("refine.k", [], ValueError, "no values"),
    ("model.primitives", [1], KeyError, "no config field"),
])
def test_bad_parameters_are_refused_before_any_work(tiny_cfg, tmp_path: Path, param, values, exc, match) -> None:
    with pytest.raises(exc, match=match):
        run_study(tiny_cfg, tmp_path, param=param, values=values)
    assert not any(tmp_path.iterdir())


def test_navigation_refine_seed_study_shares_one_warm_start(tmp_path: Path) -> None:
    """The paper's 32-seed study on NaviTrace in miniature: two refinement seeds, one warm start, scores."""
    from rbencore_nav.recipe.config import load_config

    cfg = load_config(REPO / "configs" / "tiny_navitrace.yaml",
                      ["data.max_train=2", "train.max_steps=1", "train.batch_size=2",
                       "train.time_budget_s=0", "refine.k=2", "refine.max_new_tokens=12", "predict.max_new_tokens=16",
                       "predict.batch_size=8", "warmstart.m=2"])
    rep = run_study(cfg, tmp_path, param="refine.seed", values=[0, 1], baselines=False, figures=True)
    assert [(c["cell"], c["seed"]) for c in rep.cells] == [("refine_seed0_s0", 0), ("refine_seed1_s1", 1)]
    assert sorted(p.name for p in (tmp_path / "warmstart").iterdir()) == ["shared"] and rep.fit is None
    assert "navitrace.score.overall" in rep.cells[0]["metrics"]
    assert rep.cells[0]["units"]["navitrace.score.overall"] == "score"
    saved = _strict_load(tmp_path / "ablation.json")
    assert saved["headline_metrics"] == ["navitrace.score.overall"] and saved["presets"] == ["navitrace"]
    assert (tmp_path / "primitive_freq_vs_refine_seed.png").is_file()


def _cell(k: int, seed: int, y: float | None) -> dict:
    return {"value": k, "seed": seed, "k": k, "cell": f"K{k}_s{seed}", "metrics": {"m.collision.avg": y},
            "units": {"m.collision.avg": "percent"}, "counts": {"n_samples": 4, "n_valid": 4, "n_invalid": 0,
                                                                "n_missing": 0, "n_fallback": 1},
            "refined_freq": {"A": 0.5}, "mean_ess": 1.5, "mean_tokens": 10.0, "reused": False}


def test_fit_study_refusals_are_flagged() -> None:
    three = [_cell(k, 0, 3.0 / k) for k in (1, 2, 4)]
    assert fit_study(three, "m.collision.avg", n_boot=0)["degenerate"] == ["few_k"]
    two = fit_study([_cell(k, 0, 1.0 / k) for k in (1, 2)], "m.collision.avg", n_boot=0)
    assert (two["ok"], two["degenerate"], two["a"], two["formula"]) == (False, ["few_k"], None, None)
    assert "refused" in two["note"]
    flat = fit_study([_cell(k, 0, 0.5) for k in (1, 2, 4, 8)], "m.collision.avg", n_boot=0)
    assert flat["degenerate"] == ["zero_variance"] and flat["r2"] is None
    missing = fit_study([_cell(1, 0, None), *three], "m.collision.avg", n_boot=0)
    assert missing["degenerate"] == ["invalid_values"]
    # (a/K)^b + c with a = 4, b = 1, c = 0.5 at K = 1, 2, 4, 8: y = 4.5, 2.5, 1.5, 1.0 exactly
    law = fit_study([_cell(k, 0, 4.0 / k + 0.5) for k in (1, 2, 4, 8)], "m.collision.avg", n_boot=0)
    assert law["ok"] and law["a"] == pytest.approx(4.0, rel=1e-6) and law["c"] == pytest.approx(0.5, abs=1e-6)


def test_tidy_rows_hand_built() -> None:
    rows = tidy_rows("refine.k", [_cell(4, 1, 2.5)])
    assert rows[0] == {"param": "refine.k", "value": 4, "K": 4, "seed": 1, "metric": "m.collision.avg", "y": 2.5,
                       "unit": "percent", "n_samples": 4, "n_valid": 4, "n_invalid": 0, "n_fallback": 1,
                       "reused": False, "cell": "K4_s1"}
    assert [r["metric"] for r in rows] == ["m.collision.avg", "refined_freq.A", "mean_ess", "mean_tokens"]
    assert "K" not in tidy_rows("refine.temperature", [_cell(4, 1, None)])[0]
    assert tidy_rows("refine.k", [_cell(4, 1, None)])[0]["y"] == ""


def test_cli_refuses_unknown_field(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = main(["ablate", "--param", "refine.nope", "--values", "1,2", "--out", str(tmp_path / "a")])
    assert rc == 2 and "no config field 'nope'" in capsys.readouterr().err
    assert main(["ablate", "--param", "refine.k", "--values", "1,2,3"]) == 2
    assert "--out required" in capsys.readouterr().err


def test_strict_replaces_non_finite_numbers() -> None:
    import numpy as np

    from rbencore_nav.recipe.study import strict

    assert strict({"a": np.float32("nan"), "b": [np.int64(3), float("inf")], "c": (np.float64(1.5),)}) == \
        {"a": None, "b": [3, None], "c": [1.5]}
