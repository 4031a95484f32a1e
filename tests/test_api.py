"""rbencore_nav.api: evaluate() on every input form, refusals that name the argument, the typed result."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.api import EvalResult, evaluate, metric_names, prediction_sets, sample_path
from rbencore_nav.evaluation.evaluate import evaluate_reports
from rbencore_nav.evaluation.reference_files import load_planning_gt
from rbencore_nav.evaluation.report import EvalReport

NUSC = sample_path("nuscenes")
NAV = sample_path("navitrace")
BUNDLE = NUSC / "eval_bundle"


def _numbers(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "prediction"}


def test_sample_path_finds_the_bundled_samples() -> None:
    assert (sample_path("nuscenes") / "eval_bundle").is_dir() and (sample_path("navitrace") / "preds").is_dir()
    assert sample_path() == sample_path("nuscenes").parent
    with pytest.raises(ValueError, match="unknown sample 'nope'"):
        sample_path("nope")
    assert {"uniad", "stp3", "navitrace", "navitrace-strict"} <= set(metric_names())


def test_gt_as_prediction_scores_zero_in_every_form() -> None:
    gt = load_planning_gt(BUNDLE)
    as_dict = evaluate("uniad", {t: gt.traj[i] for i, t in enumerate(gt.tokens)}, BUNDLE, name="gt")
    as_array = evaluate("uniad", gt.traj.copy(), BUNDLE, name="gt")
    [report] = as_dict
    assert report.counts.n_valid == len(gt.tokens) == 8 and report.counts.n_invalid == 0
    assert all(report.value("l2", h) == 0.0 for h in ("1s", "2s", "3s", "avg"))
    assert as_dict.records() == as_array.records()


def test_a_constant_offset_is_its_l2_at_every_horizon() -> None:
    gt = load_planning_gt(BUNDLE)
    shifted = {t: gt.traj[i] + np.array([1.0, 0.0]) for i, t in enumerate(gt.tokens)}  # 1 m to the right
    result = evaluate(["uniad", "stp3"], shifted, gt)
    for r in result:
        for h in ("1s", "2s", "3s", "avg"):
            assert r.value("l2", h) == pytest.approx(1.0, rel=1e-6)


def test_file_dict_and_named_sets_give_the_same_numbers() -> None:
    path = NUSC / "preds" / "noisy_gt.json"
    from_file = evaluate(["uniad", "stp3"], path, BUNDLE)
    from_dict = evaluate(["uniad", "stp3"], {k: np.asarray(v) for k, v in json.loads(path.read_text()).items()},
                         BUNDLE)
    named = evaluate(["uniad", "stp3"], {"a": path, "b": NUSC / "preds" / "constant_velocity.json"}, BUNDLE)
    assert [r.pred_name for r in from_file] == ["noisy_gt", "noisy_gt"]
    assert [_numbers(a) for a in from_file.records()] == [_numbers(b) for b in from_dict.records()]
    assert [(r.metric, r.pred_name) for r in named] == [("uniad", "a"), ("uniad", "b"), ("stp3", "a"), ("stp3", "b")]
    assert _numbers(named.report("uniad", "a").record()) == _numbers(from_file.records()[0])


def test_navitrace_string_metric_is_one_metric_and_traces_equal_the_file() -> None:
    path = NAV / "preds" / "noisy_gt.jsonl"
    result = evaluate("navitrace", path, NAV)
    assert [(r.metric, r.pred_name) for r in result] == [("navitrace", "noisy_gt")]
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    traces = {(r["sample_id"], r["embodiment"]): r.get("trace") for r in rows}
    from_dict = evaluate("navitrace", traces, NAV, name="noisy_gt")
    assert from_dict.records() == result.records()
    rec = result.records()[0]
    assert rec["n_samples"] == 30 and rec["n_valid"] == 30 and rec["n_fallback"] is None and rec["n_scenarios"] == 8
    assert rec["score_overall"] == result.reports[0].result.overall.mean


def test_a_bare_string_where_a_list_is_meant_is_refused() -> None:
    with pytest.raises(TypeError, match="sample_ids: expected a list, got the string 'synthetic_val_000'"):
        evaluate("navitrace", NAV / "preds" / "noisy_gt.jsonl", NAV, sample_ids="synthetic_val_000")
    with pytest.raises(TypeError, match="metrics: expected a list, got the string 'navitrace'"):
        evaluate_reports("navitrace", {"p": NAV / "preds" / "noisy_gt.jsonl"}, NAV)
    with pytest.raises(TypeError, match="sample_ids"):
        evaluate("uniad", NUSC / "preds" / "noisy_gt.json", BUNDLE, sample_ids="abc")


def test_unusable_inputs_are_refused_naming_what() -> None:
    with pytest.raises(ValueError, match="mix the families"):
        evaluate(["uniad", "navitrace"], NUSC / "preds" / "noisy_gt.json", BUNDLE)
    with pytest.raises(KeyError, match="unknown metric 'nope'"):
        evaluate("nope", NUSC / "preds" / "noisy_gt.json", BUNDLE)
    with pytest.raises(ValueError, match=r"\(N, 6, 2\) with N = 8"):
        evaluate("uniad", np.zeros((3, 6, 2)), BUNDLE)
    with pytest.raises(ValueError, match="field 'trajectory' must be 6"):
        evaluate("uniad", {"tok": np.zeros((5, 2))}, BUNDLE)
    with pytest.raises(ValueError, match="name: names a single prediction set"):
        prediction_sets({"a": "x.json", "b": "y.json"}, name="c")


def test_result_to_dict_to_frame_and_the_missing_pandas_message(monkeypatch: pytest.MonkeyPatch) -> None:
    result = evaluate(["uniad"], {"noisy": NUSC / "preds" / "noisy_gt.json"}, BUNDLE)
    assert isinstance(result, EvalResult) and len(result) == 1
    d = result.to_dict()
    assert d["records"] == result.records() and d["results"][0]["metric"] == "uniad"
    with pytest.raises(AttributeError):
        result.reports = ()  # frozen
    pd = pytest.importorskip("pandas")
    frame = result.to_frame()
    assert isinstance(frame, pd.DataFrame) and frame.shape[0] == 1
    assert frame.loc[0, "l2_avg"] == result.reports[0].value("l2", "avg")
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "rbencore-nav\[pandas\]"'):
        result.to_frame()


def test_report_round_trips_through_its_dict() -> None:
    for r in [*evaluate(["uniad", "stp3"], NUSC / "preds" / "noisy_gt.json", BUNDLE),
              *evaluate(["navitrace-strict"], NAV / "preds" / "noisy_gt.jsonl", NAV)]:
        back = EvalReport.from_dict(json.loads(json.dumps(r.to_dict())))
        assert back.record() == r.record() and back.counts == r.counts


def test_exclude_fallback_leaves_fallback_rows_unscored(tmp_path: Path) -> None:
    gt = load_planning_gt(BUNDLE)
    path = tmp_path / "predictions.jsonl"
    path.write_text("".join(json.dumps({"token": t, "trajectory": gt.traj[i].tolist(), "parse_failed": i == 0})
                            + "\n" for i, t in enumerate(gt.tokens)))
    [scored] = evaluate("uniad", path, gt)
    [parsed] = evaluate("uniad", path, gt, exclude_fallback=True)
    assert (scored.counts.n_valid, scored.counts.n_fallback) == (8, 1)
    assert (parsed.counts.n_valid, parsed.counts.n_invalid, parsed.counts.n_fallback) == (7, 1, 0)


def test_planning_sample_ids_score_exactly_those_tokens() -> None:
    path = NUSC / "preds" / "noisy_gt.json"
    [full] = evaluate("uniad", path, BUNDLE)
    tokens = [full.rows[5]["sample_id"], full.rows[2]["sample_id"]]
    [sub] = evaluate("uniad", path, BUNDLE, sample_ids=tokens)
    assert (sub.counts.n_samples, sub.counts.n_valid, sub.counts.n_extra) == (2, 2, 6)
    assert list(sub.rows) == [full.rows[5], full.rows[2]]  # per-sample numbers as in the full evaluation
    with pytest.raises(ValueError, match="not in the GT"):
        evaluate("uniad", path, BUNDLE, sample_ids=["nope"])
