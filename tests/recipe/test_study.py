"""``run_ablation`` / ``rbencore-nav ablate`` on the tiny recipe: a refine.k ablation with K in {1, 2, 3}."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import pytest

from rbencore_nav.cli.main import main
from rbencore_nav.recipe.study import METRIC_COLUMNS, point_name, run_ablation, with_value

KS = [1, 2, 3]


def _mtimes(root: Path) -> dict[str, int]:
    files = [*root.rglob("stage.json"), *root.rglob("eval.json"), *root.rglob("adapter_model.safetensors")]
    return {str(f.relative_to(root)): f.stat().st_mtime_ns for f in files}


@pytest.fixture(scope="module")
def abl_cfg(tiny_cfg):
    """The session recipe (same data and base) with one 2-sequence optimizer step per stage and short posterior
    samples, to keep three refine -> bootstrap -> predict cycles cheap on CPU."""
    return dataclasses.replace(tiny_cfg, train=dataclasses.replace(tiny_cfg.train, max_steps=1, batch_size=2),
                               refine=dataclasses.replace(tiny_cfg.refine, max_new_tokens=12))


@pytest.fixture(scope="module")
def k_ablation(abl_cfg, tiny_recipe: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("ablate_k")
    report = run_ablation(abl_cfg, out, param="refine.k", values=KS, seeds=(0,), data_root=tiny_recipe["root"],
                          n_boot=0)
    return {"out": out, "report": report, "mtimes": _mtimes(out)}


def test_csv_rows_and_columns(k_ablation: dict, tiny_recipe: dict) -> None:
    out, report = k_ablation["out"], k_ablation["report"]
    with open(out / "ablation.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    header = list(rows[0])
    names = [t.name for t in tiny_recipe["data"].types]
    assert header[:2] == ["k", "seed"]
    assert set(METRIC_COLUMNS) | {"n_parse_failed", "mean_tokens", "mean_ess", "run_dir"} <= set(header)
    assert [c for c in header if c.startswith("freq_")] == [f"freq_{n}" for n in names]
    assert [int(r["k"]) for r in rows] == KS and {r["seed"] for r in rows} == {"0"}
    for r, rec in zip(rows, report.rows, strict=True):
        assert int(r["n_samples"]) == 3 and 0 <= int(r["n_parse_failed"]) <= 3
        assert all(math.isfinite(float(r[c])) for c in METRIC_COLUMNS)
        assert all(0.0 <= float(r[c]) <= 100.0 for c in METRIC_COLUMNS if "_col_" in c)
        assert 1.0 - 1e-9 <= float(r["mean_ess"]) <= int(r["k"]) + 1e-9
        assert float(r["uniad_col_avg"]) == pytest.approx(rec.metrics["uniad_col_avg"])
    assert float(rows[0]["mean_ess"]) == pytest.approx(1.0)  # K = 1: a single candidate has ESS 1


def test_runs_share_one_warmstart_and_use_their_k(k_ablation: dict, tiny_recipe: dict) -> None:
    out = k_ablation["out"]
    assert sorted(p.name for p in out.glob("warmstart*")) == ["warmstart_s0"]
    n_train = len(tiny_recipe["data"].train)
    for k in KS:
        point = out / point_name("refine.k", k, 0)
        assert point.name == f"k{k}_s0" and not (point / "warmstart").exists()
        stage = json.loads((point / "refine" / "stage.json").read_text())
        assert stage["k"] == k and stage["config"]["warm_dir"] == str(out / "warmstart_s0")
        refined = [json.loads(x) for x in (point / "refine" / "refined.jsonl").read_text().splitlines()]
        assert len(refined) == n_train and all(len(r["candidates"]) == k for r in refined)
        boot = json.loads((point / "bootstrap" / "stage.json").read_text())
        assert boot["config"]["recipe"]["refine"]["k"] == k and boot["config"]["recipe"]["seed"] == 0
        assert (point / "predict" / "predictions.json").is_file()
    k1 = json.loads((out / "k1_s0" / "refine" / "primitive_stats.json").read_text())
    assert all(p["freq_refined"] == p["freq_candidates"] for p in k1["primitives"])  # K = 1 resamples nothing


def test_json_and_plots(k_ablation: dict) -> None:
    out, report = k_ablation["out"], k_ablation["report"]
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["param"] == "refine.k" and saved["column"] == "k" and len(saved["rows"]) == 3
    assert saved["config"]["refine"]["k"] == 3 and saved["env"]["versions"]
    assert saved["rows"] == [r.to_dict() for r in report.rows]
    for name in ("metrics_vs_k.png", "primitive_freq_vs_k.png"):
        assert (out / name).stat().st_size > 1000
    assert (report.fit is None) == bool(report.fit_note)
    assert (out / "k_scaling.png").is_file() == (report.fit is not None)


def test_fit_scaling_cli_accepts_the_csv(k_ablation: dict, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    out, report = k_ablation["out"], k_ablation["report"]
    capsys.readouterr()
    rc = main(["fit-scaling", str(out / "ablation.csv"), "--k-col", "k", "--y-col", "uniad_col_avg",
               "--n-boot", "0"])
    cap = capsys.readouterr()
    # 3 distinct K satisfy fit_k_scaling's input contract, but three parameters through three K is a degenerate
    # fit (few_k), as is non-convergence: exit 1 with the reasons on stderr (exit-code contract)
    assert rc == 1 and "degenerate fit" in cap.err
    if report.fit is not None:
        assert "few_k" in cap.err and f"a = {report.fit['a']:.6g}  b = {report.fit['b']:.6g}" in cap.out
    else:
        assert "no_convergence" in cap.err and "did not converge" in report.fit_note
    lines = (out / "ablation.csv").read_text().splitlines()
    two = tmp_path / "two_k.csv"
    two.write_text("\n".join(lines[:3]) + "\n")
    assert main(["fit-scaling", str(two), "--k-col", "k", "--y-col", "uniad_col_avg"]) == 2
    assert "need at least 3 distinct K" in capsys.readouterr().err


def test_rerun_resumes_without_retraining(k_ablation: dict, abl_cfg, tiny_recipe: dict) -> None:
    out = k_ablation["out"]
    again = run_ablation(abl_cfg, out, param="refine.k", values=KS, seeds=(0,), data_root=tiny_recipe["root"],
                         n_boot=0)
    assert _mtimes(out) == k_ablation["mtimes"] and len(k_ablation["mtimes"]) == 2 + 4 * len(KS)
    assert again.rows == k_ablation["report"].rows


@pytest.mark.parametrize(("param", "values", "match"), [
    ("train.lr", [1e-3], "not supported; supported: refine.k, warmstart.d"),
    ("refine.k", [0, 2], "integer >= 1"),
    ("refine.k", [2.5], "integer >= 1"),
    ("refine.k", [2, 2], "duplicate"),
    ("warmstart.d", [1.5], r"in \[0, 1\]"),
    ("refine.k", [], "no values"),
])
def test_bad_parameters_are_refused(tiny_cfg, tmp_path: Path, param: str, values: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        run_ablation(tiny_cfg, tmp_path, param=param, values=values)
    assert not any(tmp_path.iterdir())  # refused before any work


def test_cli_refuses_unsupported_param(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = main(["ablate", "--param", "train.lr", "--values", "1,2", "--out", str(tmp_path / "a")])
    assert rc == 2 and "supported: refine.k, warmstart.d" in capsys.readouterr().err
    assert main(["ablate", "--param", "refine.k", "--values", "1,2,3"]) == 2
    assert "--out required" in capsys.readouterr().err


def test_value_override_and_folder_names(tiny_cfg) -> None:
    cfg = with_value(tiny_cfg, "warmstart.d", 0.3)
    assert cfg.warmstart.d == 0.3 and cfg.warmstart.m == tiny_cfg.warmstart.m and tiny_cfg.warmstart.d == 0.5
    assert with_value(tiny_cfg, "refine.k", 8).refine.k == 8 and tiny_cfg.refine.k == 3
    assert point_name("warmstart.d", 0.1, 2) == "d0.1_s2" and point_name("refine.k", 16, 0) == "k16_s0"


def test_non_driving_recipe_is_refused(tiny_cfg, tmp_path: Path) -> None:
    nav = dataclasses.replace(tiny_cfg, data=dataclasses.replace(tiny_cfg.data, domain="navigation"))
    with pytest.raises(ValueError, match="UniAD/ST-P3"):
        run_ablation(nav, tmp_path, param="warmstart.d", values=[0.5])
