"""evaluation.report and the summary.json layout: typed counts, fractions, the flat record, the preset once."""

from __future__ import annotations

import pytest

from rbencore_nav.api import evaluate, sample_path
from rbencore_nav.evaluation.report import EvalCounts, record_key
from rbencore_nav.evaluation.results import results_dict

NUSC, NAV = sample_path("nuscenes"), sample_path("navitrace")


def test_counts_dict_holds_only_the_family_counts() -> None:
    planning = EvalCounts(10, 7, 2, 1, n_fallback=1, n_gt_collision=0, n_masked_steps=3)
    navitrace = EvalCounts(4, 3, 1, 0, n_fallback=None, n_scenarios=2)
    assert "n_scenarios" not in planning.to_dict() and "n_fallback" not in navitrace.to_dict()
    assert EvalCounts.from_dict(planning.to_dict()) == planning
    assert EvalCounts.from_dict(navitrace.to_dict()) == navitrace


def test_fractions_follow_the_counting_rules() -> None:
    [r] = evaluate("uniad", NUSC / "preds" / "noisy_gt.json", NUSC / "eval_bundle")
    from dataclasses import replace

    # (n_invalid + n_fallback) / (n_samples - n_missing) = (2 + 1) / (10 - 1); missing 1 / 10
    r = replace(r, counts=EvalCounts(10, 6, 2, 1, n_fallback=1))
    assert r.invalid_fraction == pytest.approx(3 / 9) and r.missing_fraction == pytest.approx(0.1)
    r = replace(r, counts=EvalCounts(4, 3, 1, 0, n_fallback=None))
    assert r.invalid_fraction == pytest.approx(0.25)


def test_record_keys() -> None:
    assert record_key("Legged Robot") == "legged_robot" and record_key("1s") == "1s" and record_key("avg") == "avg"


def test_summary_json_stores_each_preset_once_beside_flat_records() -> None:
    reports = [*evaluate(["uniad", "stp3"], {"a": NUSC / "preds" / "noisy_gt.json",
                                             "b": NUSC / "preds" / "constant_velocity.json"}, NUSC / "eval_bundle"),
               *evaluate("navitrace", NAV / "preds" / "noisy_gt.jsonl", NAV)]
    d = results_dict(reports, {"out": "x"})
    assert d["version"] == 2 and list(d["metrics"]) == ["uniad", "stp3", "navitrace"]
    assert d["metrics"]["stp3"]["parameters"]["averaging"] == "mean_upto"
    assert [(x["metric"], x["prediction"]) for x in d["records"]] == [(x["metric"], x["pred_name"])
                                                                      for x in d["results"]]
    for res in d["results"]:
        assert "spec" not in res and not isinstance(res["summary"].get("preset"), dict)
    uniad_a = d["records"][0]
    assert uniad_a["l2_avg"] == d["results"][0]["summary"]["l2"]["avg"]
    assert uniad_a["collision_3s"] == d["results"][0]["summary"]["collision"]["3s"]
    nav = d["records"][-1]
    assert nav["score_overall"] == d["results"][-1]["summary"]["overall"]["mean"]
    assert nav["score_legged_robot"] == d["results"][-1]["summary"]["per_embodiment"]["Legged Robot"]["mean"]
