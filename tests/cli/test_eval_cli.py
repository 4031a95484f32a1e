"""End-to-end tests of ``rbencore-nav eval``, ``list-metrics`` and ``fit-scaling`` (in-process)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from rbencore_nav.cli.main import main
from rbencore_nav.evaluation.gt_bundle import save_planning_bundle


@pytest.mark.parametrize("cmd", ["eval", "list-metrics", "fit-scaling", "plot"])
def test_help_exits_zero(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([cmd, "--help"])
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def _planning_case(tmp_path, with_stp3=True):
    """Two stationary GT tokens; the 'shift' prediction sits 3 m to the right and hits a block in token a at
    step index 3 (cells row 100, col 106: the shifted footprint covers cols 104..107, the GT's 98..101)."""
    occ = np.zeros((2, 6, 200, 200), np.uint8)
    occ[0, 3, 100, 106] = 1
    traj = np.zeros((2, 6, 2))
    mask = np.ones((2, 6, 2), np.uint8)
    save_planning_bundle(tmp_path / "gt", ["a", "b"], traj, mask, occ, occ.copy() if with_stp3 else None,
                         meta={"source": "test"})
    shift = {t: [[3.0, 0.0]] * 6 for t in ("a", "b")}
    (tmp_path / "shift.json").write_text(json.dumps(shift))
    (tmp_path / "replay.json").write_text(json.dumps({t: [[0.0, 0.0]] * 6 for t in ("a", "b")}))
    return tmp_path / "gt"


def test_planning_end_to_end(tmp_path, capsys):
    gt = _planning_case(tmp_path)
    rc = main(["eval", "--metric", "uniad", "--metric", "stp3", "--pred", f"replay={tmp_path / 'replay.json'}",
               "--pred", str(tmp_path / "shift.json"), "--gt", str(gt), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "L2 (m)" in out and "Col. (%)" in out and "Avg." in out
    rows = [[c.strip() for c in ln.split("│")[1:-1]] for ln in out.splitlines() if "│" in ln]
    # uniad: Col at 1s/2s/3s = 0 / 50 / 0 %, Avg 16.67; stp3: 0 / 12.5 / 8.33, Avg 6.94; L2 = 3 m everywhere
    assert ["shift", "L2 (m)", "3.00", "3.00", "3.00", "3.00", "2", "0", "0", "0", "0"] in rows
    assert ["", "Col. (%)", "0.00", "50.00", "0.00", "16.67", "", "", "", "", ""] in rows
    assert ["", "Col. (%)", "0.00", "12.50", "8.33", "6.94", "", "", "", "", ""] in rows
    assert ["replay", "L2 (m)", "0.00", "0.00", "0.00", "0.00", "2", "0", "0", "0", "0"] in rows
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["format"] == "rbencore-eval"
    assert set(summary["env"]) >= {"versions", "git_sha", "config_hash"}
    assert summary["env"]["versions"]["numpy"] == np.__version__
    assert summary["config"]["gt"] == str(gt) and summary["config"]["allow_pickle"] is False
    res = {(r["metric"], r["pred_name"]): r for r in summary["results"]}
    u = res[("uniad", "shift")]
    assert summary["metrics"]["uniad"]["parameters"]["averaging"] == "at" and u["metric_version"] == "1"
    assert summary["metrics"]["stp3"]["parameters"]["averaging"] == "mean_upto"
    assert "spec" not in u and "preset" not in u["summary"]  # the parameters are stored once, under "metrics"
    assert u["counts"] == {"n_samples": 2, "n_valid": 2, "n_invalid": 0, "n_missing": 0, "n_extra": 0,
                           "n_fallback": 0, "n_gt_collision": 0, "n_masked_steps": 0}
    assert u["summary"]["collision"]["2s"] == pytest.approx(50.0)
    with open(tmp_path / "out" / u["per_sample_csv"], newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["sample_id"] for r in rows] == ["a", "b"]
    assert rows[0]["col_2s"] == "1" and rows[1]["col_2s"] == "0" and float(rows[0]["l2_3s"]) == 3.0
    assert list(rows[0])[:2] == ["sample_id", "valid"] and list(rows[0])[-1] == "error"


def test_stp3_without_pedestrian_grid_is_noted(tmp_path, capsys):
    gt = _planning_case(tmp_path, with_stp3=False)
    assert main(["eval", "--metric", "stp3", "--pred", str(tmp_path / "shift.json"), "--gt", str(gt)]) == 0
    assert "vehicle-only grid was used" in capsys.readouterr().out


def test_missing_invalid_and_threshold(tmp_path, capsys):
    gt = _planning_case(tmp_path)
    (tmp_path / "half.json").write_text(json.dumps({"a": [[0.0, 0.0]] * 6, "zzz": [[0.0, 0.0]] * 6}))
    assert main(["eval", "--pred", str(tmp_path / "half.json"), "--gt", str(gt)]) == 2
    assert "1 of 2 GT tokens have no prediction (first: ['b'])" in capsys.readouterr().err
    # --allow-missing: the missing row is counted apart; the one predicted row is valid (invalid fraction 0)
    assert main(["eval", "--pred", str(tmp_path / "half.json"), "--gt", str(gt), "--allow-missing"]) == 0
    capsys.readouterr()
    assert main(["eval", "--pred", str(tmp_path / "half.json"), "--gt", str(gt), "--allow-missing",
                 "--max-missing-frac", "0.4"]) == 1
    err = capsys.readouterr().err
    assert "missing fraction 0.500" in err and "exceeds --max-missing-frac 0.4" in err and "invalid fraction" not in err
    out_dir = tmp_path / "res"
    out = out_dir / "summary.json"
    assert main(["eval", "--metric", "uniad", "--pred", str(tmp_path / "half.json"), "--gt", str(gt),
                 "--allow-missing", "--out", str(out_dir)]) == 0
    r = json.loads(out.read_text())["results"][0]
    assert (r["counts"]["n_valid"], r["counts"]["n_missing"], r["counts"]["n_extra"]) == (1, 1, 1)
    assert (r["invalid_fraction"], r["missing_fraction"]) == (0.0, 0.5)
    assert (out_dir / r["per_sample_csv"]).exists()
    rows = [{"token": "a", "trajectory": None, "parse_failed": True}, {"token": "b", "trajectory": [[0, 0]] * 6}]
    (tmp_path / "p.jsonl").write_text("".join(json.dumps(x) + "\n" for x in rows))
    assert main(["eval", "--metric", "uniad", "--pred", str(tmp_path / "p.jsonl"), "--gt", str(gt),
                 "--max-invalid-frac", "0.5", "--out", str(out_dir)]) == 0
    r = json.loads(out.read_text())["results"][0]
    assert (r["counts"]["n_valid"], r["counts"]["n_invalid"]) == (1, 1)


def _nav_root(tmp_path):
    from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples

    return make_navitrace_samples(tmp_path / "navitrace", n=2, seed=0)


def test_navitrace_end_to_end_hand_scored(hand_navitrace, tmp_path, capsys):
    """One scenario scored by hand (derivation in conftest ``_hand_costs``): both presets, trace and text rows."""
    h = hand_navitrace
    rc = main(["eval", "--metric", "navitrace", "--metric", "navitrace-strict", "--nav-pred", f"m={h.pred}",
               "--nav-pred", f"txt={h.text_pred}", "--nav-gt", str(h.root), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0 and "Overall" in out and "embodiment: Human" in out and "valid/invalid" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    res = summary["results"]
    assert [(r["metric"], r["pred_name"]) for r in res] == [("navitrace", "m"), ("navitrace", "txt"),
                                                            ("navitrace-strict", "m"), ("navitrace-strict", "txt")]
    human, bicycle = h.score("Human"), h.score("Bicycle")
    assert human == pytest.approx(89.94787, abs=1e-5) and bicycle == pytest.approx(90.26698, abs=1e-5)
    for r in res:
        assert summary["metrics"][r["metric"]]["parameters"]["reference_commit"] == "2a7bfcb"
        assert r["counts"]["n_samples"] == 2 and r["counts"]["n_valid"] == 2 and r["counts"]["n_scenarios"] == 1
        s = r["summary"]
        assert s["overall"]["mean"] == pytest.approx((human + bicycle) / 2, abs=1e-9)
        assert s["per_embodiment"]["Human"]["mean"] == pytest.approx(human, abs=1e-9)
        assert s["per_embodiment"]["Bicycle"]["mean"] == pytest.approx(bicycle, abs=1e-9)
        assert s["per_category"]["Accessibility"]["mean"] == pytest.approx((human + bicycle) / 2, abs=1e-9)
        with open(tmp_path / "out" / r["per_sample_csv"], newline="") as fh:
            rows = {row["embodiment"]: row for row in csv.DictReader(fh)}
        hu = rows["Human"]
        assert (float(hu["dtw"]), float(hu["fde"])) == (pytest.approx(120.0, abs=1e-9), pytest.approx(40.0, abs=1e-9))
        assert float(hu["penalty"]) == pytest.approx(10240 / 62, abs=1e-9) and hu["best_gt"] == "1"
        assert float(hu["cost"]) == pytest.approx(h.costs["Human"], abs=1e-9)
        assert h.costs["Human"] < h.costs["Human_far"]  # so GT #1 (the near one) is the minimum
        assert float(rows["Bicycle"]["penalty"]) == pytest.approx(9600 / 62, abs=1e-9)
        assert float(rows["Bicycle"]["cost"]) == pytest.approx(h.costs["Bicycle"], abs=1e-9)
    assert f"{(human + bicycle) / 2:.2f}" in out


def test_navitrace_same_flags_and_missing_rows(tmp_path, capsys):
    files = _nav_root(tmp_path)
    lines = files.preds["noisy_gt_text"].read_text().splitlines()
    (tmp_path / "part.jsonl").write_text("\n".join(lines[1:]) + "\n")
    args = ["eval", "--metric", "navitrace", "--pred", str(tmp_path / "part.jsonl"), "--gt", str(files.root)]
    assert main(args) == 2
    assert "have no prediction" in capsys.readouterr().err
    assert main([*args, "--allow-missing", "--max-invalid-frac", "0.9", "--out", str(tmp_path / "o")]) == 0
    r = json.loads((tmp_path / "o" / "summary.json").read_text())["results"][0]
    assert r["counts"]["n_missing"] == 1 and r["summary"]["overall"]["n_invalid"] == 1


def test_bundled_layout_without_arguments(tmp_path, capsys):
    root = tmp_path / "samples"
    _planning_case(root / "nuscenes")
    (root / "nuscenes" / "gt").rename(root / "nuscenes" / "eval_bundle")
    (root / "nuscenes" / "preds").mkdir()
    (root / "nuscenes" / "shift.json").rename(root / "nuscenes" / "preds" / "shift.json")
    _nav_root(root)
    assert main(["eval", "--samples-root", str(root)]) == 0
    out = capsys.readouterr().out
    for title in ("uniad (metric v1)", "stp3 (metric v1)", "navitrace (metric v1"):
        assert title in out
    assert out.count("straight_forward") == 1 and "shift" in out


def test_list_metrics(capsys):
    assert main(["list-metrics"]) == 0
    out = capsys.readouterr().out
    for name in ("uniad", "stp3", "navitrace", "navitrace-strict"):
        assert name in out
    assert main(["eval", "--list-metrics"]) == 0
    assert "navitrace-strict" in capsys.readouterr().out
    assert main(["list-metrics", "--json"]) == 0
    specs = json.loads(capsys.readouterr().out)
    assert {s["name"] for s in specs} >= {"uniad", "stp3"} and "parameters" in specs[0]


def test_fit_scaling_cli(tmp_path, capsys):
    k = [1, 2, 4, 8, 12, 16, 32]
    rows = ["K,y"] + [f"{v},{(3.65 / v) ** 1.65 + 0.25!r}" for v in k]
    (tmp_path / "k.csv").write_text("\n".join(rows) + "\n")
    rc = main(["fit-scaling", str(tmp_path / "k.csv"), "--out", str(tmp_path / "fit"), "--plot"])
    out = capsys.readouterr().out
    assert rc == 0 and "a = 3.65" in out and "b = 1.65" in out
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["fit"]["a"] == pytest.approx(3.65, abs=1e-6) and "git_sha" in fit["env"]
    assert (tmp_path / "fit" / "k_scaling.png").stat().st_size > 1000
    assert main(["fit-scaling", str(tmp_path / "k.csv"), "--y-col", "collision"]) == 2
    assert "no column 'collision'" in capsys.readouterr().err


def test_sample_ids_restrict_navitrace_rows(tmp_path, capsys):
    from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples

    files = make_navitrace_samples(tmp_path / "nav", n=3, seed=0)
    root = tmp_path / "nav"
    pred = files.preds["noisy_gt"]
    rows = [json.loads(x) for x in pred.read_text().splitlines()]
    ids = sorted({r["sample_id"] for r in rows})
    assert len(ids) == 3
    out = tmp_path / "res"
    rc = main(["eval", "--metric", "navitrace", "--nav-pred", str(pred), "--nav-gt", str(root),
               "--sample-ids", ids[0], "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "summary.json").read_text())["results"][0]
    n_rows = sum(1 for r in rows if r["sample_id"] == ids[0])
    assert rep["counts"]["n_scenarios"] == 1
    assert rep["counts"]["n_samples"] == n_rows and rep["counts"]["n_extra"] == len(rows) - n_rows
    (tmp_path / "ids.txt").write_text(f"{ids[0]}\n{ids[1]}\n")
    assert main(["eval", "--metric", "navitrace", "--nav-pred", str(pred), "--nav-gt", str(root),
                 "--sample-ids", str(tmp_path / "ids.txt")]) == 0
    assert main(["eval", "--metric", "navitrace", "--nav-pred", str(pred), "--nav-gt", str(root),
                 "--sample-ids", "nope"]) == 2
