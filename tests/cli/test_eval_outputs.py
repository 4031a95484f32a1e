"""``eval --out``: checked before work, written as one transaction, umask modes, summary.csv / summary.md content,
config hash without output locations; fault tests (read-only folder, path under a file, full disk, failed move)."""

from __future__ import annotations

import csv
import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.evaluation.gt_bundle import save_planning_bundle


@pytest.fixture
def case(tmp_path: Path) -> dict[str, Path]:
    """Two stationary GT tokens; ``shift`` sits 3 m right and hits a block of token a at 2 s (see test_eval_cli)."""
    occ = np.zeros((2, 6, 200, 200), np.uint8)
    occ[0, 3, 100, 106] = 1
    save_planning_bundle(tmp_path / "gt", ["a", "b"], np.zeros((2, 6, 2)), np.ones((2, 6, 2), np.uint8), occ,
                         occ.copy(), meta={"source": "test"})
    (tmp_path / "shift.json").write_text(json.dumps({t: [[3.0, 0.0]] * 6 for t in "ab"}))
    (tmp_path / "replay.json").write_text(json.dumps({t: [[0.0, 0.0]] * 6 for t in "ab"}))
    return {"gt": tmp_path / "gt", "shift": tmp_path / "shift.json", "replay": tmp_path / "replay.json"}


def _eval(cli, case: dict[str, Path], out: Path, *extra: object):
    return cli("eval", "--metric", "uniad", "--pred", case["shift"], "--gt", case["gt"], "--out", out, *extra)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_summary_csv_and_markdown(cli, case: dict[str, Path], tmp_path: Path) -> None:
    res = cli("eval", "--metric", "uniad", "--pred", case["shift"], "--pred", f"zero={case['replay']}",
              "--gt", case["gt"], "--out", tmp_path / "o")
    assert res.rc == 0 and "config:" not in res.out  # no raw config line on the console
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "per_sample_uniad_shift.csv", "per_sample_uniad_zero.csv", "summary.csv", "summary.json", "summary.md"]
    with open(tmp_path / "o" / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["metric", "kind", "method", "group", "horizon", "quantity", "value", "n_rows",
                             "n_scored", "n_fallback", "n_unscored"]
    assert len(rows) == 2 * 4 * 2  # methods x (1s 2s 3s avg) x (l2_m, collision_pct)
    got = {(r["method"], r["horizon"], r["quantity"]): r for r in rows}
    # L2 of a constant 3 m offset is 3 m at every step; UniAD collision of shift: 0 / 50 / 0 %, avg 16.67 %
    for h in ("1s", "2s", "3s", "avg"):
        assert float(got[("shift", h, "l2_m")]["value"]) == 3.0 and float(got[("zero", h, "l2_m")]["value"]) == 0.0
    assert [float(got[("shift", h, "collision_pct")]["value"]) for h in ("1s", "2s", "3s")] == [0.0, 50.0, 0.0]
    assert float(got[("shift", "avg", "collision_pct")]["value"]) == pytest.approx(50.0 / 3, abs=1e-4)
    r = got[("shift", "2s", "collision_pct")]
    assert (r["metric"], r["kind"], r["group"], r["n_rows"], r["n_scored"], r["n_unscored"]) == (
        "uniad", "planning", "all", "2", "2", "0")
    md = (tmp_path / "o" / "summary.md").read_text()
    assert "| Method | Metric | 1s | 2s | 3s | Avg. | n_valid | n_fallback | n_invalid | n_missing | n_gt_col |" in md
    assert "| shift | L2 (m) | 3.00 | 3.00 | 3.00 | 3.00 | 2 | 0 | 0 | 0 | 0 |" in md
    assert "|  | Col. (%) | 0.00 | 50.00 | 0.00 | 16.67 |  |  |  |  |  |" in md


def test_navitrace_summary_rows(cli, tmp_path: Path) -> None:
    from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples

    nav = make_navitrace_samples(tmp_path / "nav", n=2, seed=0)
    res = cli("eval", "--metric", "navitrace", "--nav-pred", nav.preds["straight_forward"], "--nav-gt", nav.root,
              "--out", tmp_path / "o")
    assert res.rc == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())["results"][0]["summary"]
    with open(tmp_path / "o" / "summary.csv", newline="") as fh:
        rows = {r["group"]: r for r in csv.DictReader(fh)}
    assert rows["overall"]["quantity"] == "score" and rows["overall"]["horizon"] == ""
    assert float(rows["overall"]["value"]) == summary["overall"]["mean"]
    assert int(rows["overall"]["n_rows"]) == summary["overall"]["n_rows"]
    for emb, stats in summary["per_embodiment"].items():
        assert float(rows[f"embodiment:{emb}"]["value"]) == stats["mean"]
    assert set(rows) == {"overall"} | {f"embodiment:{e}" for e in summary["per_embodiment"]} | {
        f"category:{c}" for c in summary["per_category"]}


def test_config_hash_ignores_the_output_folder(cli, case: dict[str, Path], tmp_path: Path) -> None:
    assert _eval(cli, case, tmp_path / "one").rc == 0
    assert _eval(cli, case, tmp_path / "two" / "res").rc == 0
    assert _eval(cli, case, tmp_path / "three", "--allow-missing").rc == 0
    one, two, three = (json.loads(p.read_text()) for p in (tmp_path / "one" / "summary.json",
                                                            tmp_path / "two" / "res" / "summary.json",
                                                            tmp_path / "three" / "summary.json"))
    assert one["config"]["out"] != two["config"]["out"]
    assert one["env"]["config_hash"] == two["env"]["config_hash"]
    assert one["env"]["config_hash"] != three["env"]["config_hash"]  # a real config change still changes it
    assert sorted(p.name for p in (tmp_path / "two" / "res").iterdir()) == [
        "per_sample_uniad_shift.csv", "summary.csv", "summary.json", "summary.md"]


def test_run_metadata_keeps_relative_paths(cli, case: dict[str, Path], tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    res = cli("eval", "--metric", "uniad", "--pred", "shift.json", "--gt", "gt", "--out", "o")
    assert res.rc == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["config"]["pred"] == {"shift": "shift.json"} and summary["config"]["gt"] == "gt"
    assert summary["results"][0]["inputs"]["pred"] == "shift.json"


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002])
def test_files_get_the_process_umask(cli, case: dict[str, Path], tmp_path: Path, mask: int) -> None:
    old = os.umask(mask)
    try:
        assert _eval(cli, case, tmp_path / "o").rc == 0
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "o").iterdir()}
    assert set(modes.values()) == {0o666 & ~mask} and len(modes) == 4


def test_out_under_a_regular_file_fails_before_work(cli, case: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    res = _eval(cli, case, tmp_path / "file" / "sub" / "o")
    assert res.rc == 2 and res.out == ""  # nothing evaluated, no table printed
    assert res.err == (f"rbencore-nav eval: error: --out {tmp_path / 'file' / 'sub' / 'o'}: is under the regular "
                       f"file {tmp_path / 'file'}, not a folder\n")
    res = _eval(cli, case, tmp_path / "file")
    assert res.rc == 2 and "is a regular file, not a folder" in res.err
    (tmp_path / "d.json").mkdir()
    res = _eval(cli, case, tmp_path / "d.json")
    assert res.rc == 2 and "is a folder (summary.json, summary.csv, summary.md go into it)" in res.err


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_folder_fails_before_work(cli, case: dict[str, Path], tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        res = _eval(cli, case, ro / "o")
    finally:
        ro.chmod(0o700)
    assert res.rc == 2 and res.out == "" and f"{ro} is not writable" in res.err


def test_read_only_folder_simulated(cli, case: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    """The same check when running as root: ``os.access`` reports what a non-root user would get."""
    real = os.access
    ro = tmp_path / "ro"
    ro.mkdir()
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro else real(p, mode, **kw))
    res = _eval(cli, case, ro / "o")
    assert res.rc == 2 and res.out == "" and res.err.endswith(f"--out {ro / 'o'}: {ro} is not writable\n")


def test_full_disk_leaves_the_previous_results(cli, case: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "o"
    assert _eval(cli, case, out).rc == 0
    before = _snapshot(out)
    real, calls = os.fsync, []

    def fsync(fd: int) -> None:
        calls.append(fd)
        if len(calls) == 2:  # the second staged file: the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    res = cli("eval", "--metric", "uniad", "--pred", f"shift={case['replay']}", "--gt", case["gt"], "--out", out)
    assert res.rc == 2 and len(calls) == 2
    assert res.err == (f"rbencore-nav eval: error: [Errno 28] could not write {out / 'summary.csv'}: "
                       "No space left on device\n")
    assert _snapshot(out) == before  # untouched: no partial set, no staging folder left behind


def test_failed_move_rolls_back(cli, case: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "o"
    assert _eval(cli, case, out).rc == 0
    before = _snapshot(out)
    real = os.replace

    def replace(src: str | Path, dst: str | Path) -> None:
        if Path(dst) == out / "summary.md" and ".rbencore-staging-" in str(src) and ".replaced" not in str(src):
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(dst))
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    res = cli("eval", "--metric", "uniad", "--pred", f"shift={case['replay']}", "--gt", case["gt"], "--out", out)
    assert res.rc == 2 and f"[Errno 5] Input/output error: '{out / 'summary.md'}'" in res.err
    assert _snapshot(out) == before  # per-sample CSV and summary.csv moved in, then rolled back


def test_new_folder_is_created_only_on_success(cli, case: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left")))
    res = _eval(cli, case, tmp_path / "new" / "o")
    assert res.rc == 2 and "could not write" in res.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt", "replay.json", "shift.json"]


def test_csv_name_clash_is_refused_before_work(cli, case: dict[str, Path], tmp_path: Path) -> None:
    res = cli("eval", "--metric", "uniad", "--pred", f"a b={case['shift']}", "--pred", f"a_b={case['replay']}",
              "--gt", case["gt"], "--out", tmp_path / "o")
    assert res.rc == 2 and res.out == "" and "per-sample CSV names clash: ['per_sample_uniad_a_b.csv']" in res.err
    assert not (tmp_path / "o").exists()


def test_console_tables_never_truncate_headers_or_cells(cli, case: dict[str, Path]) -> None:
    name = "a_very_long_method_name_" * 8  # 192 characters: wider than any terminal
    res = cli("eval", "--metric", "uniad", "--metric", "stp3", "--pred", f"{name}={case['shift']}", "--gt", case["gt"])
    assert res.rc == 0 and "…" not in res.out
    header = next(line for line in res.out.splitlines() if "Method" in line)
    assert [c.strip() for c in header.split("┃")[1:-1]] == ["Method", "Metric", "1s", "2s", "3s", "Avg.", "n_valid",
                                                            "n_fallback", "n_invalid", "n_missing", "n_gt_col"]
    assert sum(line.count(name) for line in res.out.splitlines()) == 2  # one row per metric, unwrapped
