"""``rbencore-nav fit-scaling`` on the tidy ``ablation.csv`` of a study: ``--metric`` picks one metric's rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

HEADER = "param,value,K,seed,metric,y,unit\n"


def _tidy(tmp_path: Path) -> Path:
    # uniad.collision.avg = 4/K + 0.5 exactly (a = 4, b = 1, c = 0.5); another metric interleaved
    rows = "".join(f"refine.k,{k},{k},0,uniad.collision.avg,{4 / k + 0.5!r},percent\n"
                   f"refine.k,{k},{k},0,uniad.l2.avg,1.0,m\n" for k in (1, 2, 4, 8))
    path = tmp_path / "ablation.csv"
    path.write_text(HEADER + rows)
    return path


def test_metric_selects_rows_and_defaults_k_y(cli, tmp_path: Path) -> None:
    path = _tidy(tmp_path)
    res = cli("fit-scaling", path, "--metric", "uniad.collision.avg", "--out", tmp_path / "fit", "--plot")
    assert res.rc == 0, res.err
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["fit"]["a"] == pytest.approx(4.0, rel=1e-6) and fit["fit"]["c"] == pytest.approx(0.5, abs=1e-6)
    assert fit["fit"]["n_points"] == 4 and fit["config"]["metric"] == "uniad.collision.avg"
    assert (tmp_path / "fit" / "k_scaling.png").stat().st_size > 1000


def test_metric_flat_rows_are_refused_with_exit_1(cli, tmp_path: Path) -> None:
    res = cli("fit-scaling", _tidy(tmp_path), "--metric", "uniad.l2.avg", "--out", tmp_path / "fit")
    assert res.rc == 1 and "zero_variance" in res.err
    assert json.loads((tmp_path / "fit" / "fit.json").read_text())["fit"]["a"] is None


@pytest.mark.parametrize(("args", "match"), [
    ((), "holds 2 metrics; choose one with --metric (e.g. 'uniad.collision.avg')"),
    (("--metric", "nope"), "no rows of metric 'nope'"),
])
def test_metric_errors_exit_2(cli, tmp_path: Path, args: tuple, match: str) -> None:
    res = cli("fit-scaling", _tidy(tmp_path), *args)
    assert res.rc == 2 and match in res.err


def test_metric_without_metric_column(cli, tmp_path: Path) -> None:
    (tmp_path / "d.csv").write_text("K,y\n1,3\n2,2\n4,1\n")
    res = cli("fit-scaling", tmp_path / "d.csv", "--metric", "x")
    assert res.rc == 2 and "has no 'metric' column" in res.err
