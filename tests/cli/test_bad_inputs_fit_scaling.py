"""Bad-input corpus of ``rbencore-nav fit-scaling``: CSV defects (exit 2, naming the file, line and column) and
degenerate fits (exit 1, flagged in a strict-JSON result)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

K = [1, 2, 4, 8, 16]
PAPER = "K,y\n" + "".join(f"{k},{(3.65 / k) ** 1.65 + 0.25!r}\n" for k in K)


def _strict(text: str) -> dict:
    """Parse JSON refusing NaN / Infinity tokens (what a strict reader does)."""
    def refuse(token: str) -> None:
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


CSV_ERRORS = [
    ("no_k_column", "k,y\n1,2\n", ["no column 'K'", "columns: ['k', 'y']"]),
    ("no_y_column", "K,z\n1,2\n", ["no column 'y'"]),
    ("k_word", "K,y\n1,3\nabc,2\n", ["d.csv:3", "column 'K'", "'abc' is not a number"]),
    ("y_empty", "K,y\n1,3\n2,\n", ["d.csv:3", "column 'y'", "'' is not a number"]),
    ("y_nan", "K,y\n1,3\n2,nan\n", ["d.csv:3", "column 'y'", "'nan' is not finite"]),
    ("k_inf", "K,y\ninf,3\n", ["d.csv:2", "column 'K'", "'inf' is not finite"]),
    ("short_row", "K,y\n1,3\n2\n", ["d.csv:3", "column 'y'", "None is not a number"]),
    ("duplicate_columns", "K,y,y\n1,2,3\n", ["column names ['y'] appear twice"]),
    ("bom", b"\xef\xbb\xbfK,y\n1,2\n", ["byte-order mark"]),
    ("binary", b"PK\x03\x04\x00\x00", ["binary data"]),
    ("latin1", "K,y\n1,2\xb5\n".encode("latin-1"), ["not UTF-8 text"]),
    ("empty_file", "", ["no column 'K'; columns: []"]),
    ("header_only", "K,y\n", ["need at least 3 distinct K"]),
    ("two_k", "K,y\n1,3\n2,2\n1,3.1\n", ["need at least 3 distinct K values", "got 2"]),
    ("k_zero", "K,y\n0,3\n1,2\n2,1\n", ["K must be > 0"]),
    ("k_negative", "K,y\n-1,3\n1,2\n2,1\n", ["K must be > 0"]),
]


@pytest.mark.parametrize(("content", "expect"), [c[1:] for c in CSV_ERRORS], ids=[c[0] for c in CSV_ERRORS])
def test_csv_errors(cli, input_file, tmp_path: Path, content: str | bytes, expect: list[str]) -> None:
    path = input_file("d.csv", content)
    res = cli("fit-scaling", path, "--out", tmp_path / "fit")
    assert res.rc == 2, res.err
    assert res.err.startswith(f"rbencore-nav fit-scaling: error: {path}") and res.err.count("\n") == 1
    for part in expect:
        assert part in res.err
    assert not (tmp_path / "fit" / "fit.json").exists()


def test_missing_csv_and_bad_ci(cli, tmp_path: Path) -> None:
    res = cli("fit-scaling", tmp_path / "none.csv")
    assert res.rc == 2 and "No such file or directory" in res.err and "none.csv" in res.err
    (tmp_path / "d.csv").write_text(PAPER)
    res = cli("fit-scaling", tmp_path / "d.csv", "--ci", "1.5")
    assert res.rc == 2 and f"{tmp_path / 'd.csv'}: ci must be in (0, 1), got 1.5" in res.err


def test_output_under_a_regular_file_is_refused_before_fitting(cli, tmp_path: Path) -> None:
    (tmp_path / "d.csv").write_text(PAPER)
    (tmp_path / "file").write_text("x")
    res = cli("fit-scaling", tmp_path / "d.csv", "--out", tmp_path / "file" / "fit")
    assert res.rc == 2 and f"is under the regular file {tmp_path / 'file'}, not a folder" in res.err
    assert res.out == ""  # nothing was fitted or printed
    res = cli("fit-scaling", tmp_path / "d.csv", "--out", tmp_path / "fit.json")  # --out is a folder
    assert res.rc == 2 and "is a folder (fit.json and the plot go into it)" in res.err
    res = cli("fit-scaling", tmp_path / "d.csv", "--plot")
    assert res.rc == 2 and "--plot writes into --out DIR" in res.err


# Each expected (a, b, c, R2) follows from the data alone:
# * constant_y: refused, every parameter null;
# * increasing_y / jump_at_the_end: y never rises as K^-b does (cov(y, K^-b) <= 0 for every b > 0, Chebyshev's sum
#   inequality), so the least-squares law with a, b > 0 is the constant mean(y): a = 0, b not identified (null),
#   c = mean(y) (2 and 1.2), R2 = 0;
# * three_k: 3, 2, 1.5 is exactly (2/K)^1 + 1 (differences 1 and 0.5: 2^-b = 1/2), so R2 = 1.
DEGENERATE = [
    ("constant_y", "K,y\n" + "".join(f"{k},2.5\n" for k in K), ["zero_variance"], (None, None, None, None)),
    ("increasing_y", "K,y\n" + "".join(f"{k},{i}\n" for i, k in enumerate(K)), ["not_decreasing", "flat_fit", "at_bound"],
     (0.0, None, 2.0, 0.0)),
    ("three_k", "K,y\n1,3\n2,2\n4,1.5\n", ["few_k"], (2.0, 1.0, 1.0, 1.0)),
    ("jump_at_the_end", "K,y\n1,1\n2,1\n4,1\n8,1\n16,2\n", ["not_decreasing", "flat_fit", "at_bound"],
     (0.0, None, 1.2, 0.0)),
]


@pytest.mark.parametrize(("content", "flags", "params"), [c[1:] for c in DEGENERATE], ids=[c[0] for c in DEGENERATE])
def test_degenerate_fit_exits_1_with_strict_json(cli, tmp_path: Path, content: str, flags: list[str],
                                                 params: tuple[float | None, ...]) -> None:
    (tmp_path / "d.csv").write_text(content)
    res = cli("fit-scaling", tmp_path / "d.csv", "--out", tmp_path / "fit", "--plot")
    assert res.rc == 1
    assert res.err == (f"rbencore-nav fit-scaling: degenerate fit of {tmp_path / 'd.csv'}: {', '.join(flags)} "
                       "(see `rbencore-nav fit-scaling --help`)\n")
    fit = _strict((tmp_path / "fit" / "fit.json").read_text())["fit"]
    assert fit["degenerate"] == flags
    got = tuple(fit[p] for p in ("a", "b", "c", "r2"))
    assert [v is None for v in got] == [v is None for v in params]
    assert [v for v in got if v is not None] == pytest.approx([v for v in params if v is not None], abs=1e-9)
    assert (tmp_path / "fit" / "k_scaling.png").stat().st_size > 1000
    assert (tmp_path / "fit" / "k_scaling.pdf").is_file()


def test_no_convergence_is_a_flagged_result(cli, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rbencore_nav.metrics.scaling as scaling

    def nan_fit(k: object, y: object) -> scaling.LawFit:
        nan = float("nan")
        return scaling.LawFit(nan, nan, nan, amp=nan, sse=nan)

    monkeypatch.setattr(scaling, "fit_law", nan_fit)
    (tmp_path / "d.csv").write_text(PAPER)
    res = cli("fit-scaling", tmp_path / "d.csv", "--out", tmp_path / "fit", "--plot")
    assert res.rc == 1 and "degenerate fit" in res.err and "no_convergence" in res.err
    fit = _strict((tmp_path / "fit" / "fit.json").read_text())["fit"]
    assert (fit["a"], fit["b"], fit["c"], fit["r2"], fit["degenerate"]) == (None, None, None, None, ["no_convergence"])
    assert fit["n_points"] == 5 and fit["n_k"] == 5 and not (tmp_path / "fit" / "k_scaling.png").exists()


def test_sound_fit_exits_0_without_flags(cli, tmp_path: Path) -> None:
    (tmp_path / "d.csv").write_text(PAPER)
    res = cli("fit-scaling", tmp_path / "d.csv", "--out", tmp_path / "fit")
    assert res.rc == 0 and res.err == ""
    fit = _strict((tmp_path / "fit" / "fit.json").read_text())["fit"]
    assert fit["degenerate"] == [] and fit["a"] == pytest.approx(3.65, abs=1e-6) and fit["r2"] == pytest.approx(1.0)
