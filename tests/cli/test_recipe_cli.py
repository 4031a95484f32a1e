"""Recipe subcommands' console contract: ``--show-config`` resolves ``--config`` and ``--set`` with each value's
source, ``--stage`` is required, unwritable output folders are refused before any work, the console shows INFO."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _value_lines(out: str) -> dict[str, str]:
    return {ln.split(" = ", 1)[0]: ln.split(" = ", 1)[1] for ln in out.splitlines() if " = " in ln}


@pytest.mark.parametrize("command", ["train", "refine"])
def test_show_config_prints_resolved_values_and_their_source(cli, command: str) -> None:
    cfg = REPO / "configs" / "tiny_driving.yaml"
    res = cli(command, "--config", cfg, "--set", "refine.k=3", "--set", "train.lr=1e-3", "--show-config")
    assert res.rc == 0, res.err
    lines = _value_lines(res.out)
    assert lines["refine.k"].startswith("3  # [--set refine.k=3] (int, >= 1)")
    assert lines["train.lr"].startswith("0.001  # [--set train.lr=1e-3]")
    # tiny_driving.yaml line 9: refine: {k: 16, temperature: 1.0, max_new_tokens: 400}
    assert lines["refine.max_new_tokens"].startswith(f"400  # [{cfg}:9]")
    assert lines["refine.weighting"].startswith('"joint"  # [default] (one of joint|action)')
    assert lines["name"].startswith(f'"tiny_nuscenes_sample"  # [{cfg}:3]')
    defaults = _value_lines(cli(command, "--show-config").out)
    assert defaults["refine.k"].startswith("16  # [default]") and len(defaults) == len(lines) > 50


def test_show_config_refuses_a_bad_config(cli, tmp_path: Path) -> None:
    bad = tmp_path / "c.yaml"
    bad.write_text("refine: {k: 2.7}\n")
    res = cli("train", "--config", bad, "--show-config")
    assert res.rc == 2 and f"{bad}:1: refine.k: expected an integer, got the number 2.7" in res.err


def test_train_requires_stage_and_lists_the_choices(cli, tmp_path: Path) -> None:
    res = cli("train", "--run-dir", tmp_path / "run")
    assert res.rc == 2
    assert "--stage is required: one of warmstart, bootstrap, all, noreason" in res.err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv", [
    ["train", "--stage", "warmstart", "--run-dir", "{ro}/run", "--data-root", "{tmp}/cache"],
    ["train", "--stage", "warmstart", "--run-dir", "{ro}", "--data-root", "{tmp}/cache"],
    ["refine", "--warm-run", "{tmp}", "--run-dir", "{ro}/run", "--data-root", "{tmp}/cache"],
    ["predict", "--run-dir", "{tmp}", "--demos", "{tmp}/d.jsonl", "--out", "{ro}/pred"],
    ["sim", "closed-loop", "--planner", "constant-velocity", "--out", "{ro}/cl"],
    ["eval", "--out", "{ro}/res"],
])
def test_unwritable_output_folder_is_refused_before_any_work(cli, tmp_path: Path, monkeypatch, argv) -> None:
    """A read-only folder, simulated through ``os.access`` (the tests may run as root, who may write anywhere)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    (tmp_path / "d.jsonl").write_text("{}\n")
    real_access = os.access

    def access(path, mode, *args, **kwargs):  # noqa: ANN001, ANN202
        if Path(path) == ro and mode & os.W_OK:
            return False
        return real_access(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)
    res = cli(*[a.format(ro=ro, tmp=tmp_path) for a in argv])
    assert res.rc == 2, res.err
    assert str(ro) in res.err and "not writable" in res.err and "Traceback" not in res.err
    assert list(ro.iterdir()) == [] and not (tmp_path / "cache").exists()


def test_console_shows_info_and_keeps_libraries_quiet(monkeypatch, capsys) -> None:
    from rbencore_nav.core import progress

    for key in progress.QUIET_ENV:
        monkeypatch.delenv(key, raising=False)
    progress.configure_console(0)
    logging.getLogger("rbencore_nav.recipe.stages").info("result line")
    logging.getLogger("rbencore_nav.recipe.stages").debug("debug line")
    logging.getLogger("some.library").info("library chatter")
    logging.getLogger("rbencore_nav.sim").warning("careful")
    err = capsys.readouterr().err
    assert "result line\n" in err and "debug line" not in err and "library chatter" not in err
    assert "warning: careful" in err
    assert os.environ["TRANSFORMERS_VERBOSITY"] == "error" and os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] == "1"
    assert progress.console_verbosity() == 0
    progress.configure_console(1)
    logging.getLogger("rbencore_nav.recipe.stages").debug("debug line")
    assert "debug rbencore_nav.recipe.stages: debug line" in capsys.readouterr().err
    assert progress.console_verbosity() == 1
    progress.configure_console(0)


def test_quiet_work_shows_only_its_warnings(capsys) -> None:
    """``console_for(None)`` (a seed after the first) keeps its INFO lines off the console, not its warnings."""
    from rbencore_nav.core import progress

    progress.configure_console(0)
    log = logging.getLogger("rbencore_nav.recipe.demo")
    with progress.console_for(None):
        log.info("seed 1: warmstart done")
        log.warning("seed 1: careful")
        assert progress.console_verbosity() is None  # so its own worker processes stay quiet too
    with progress.console_for(progress.console_verbosity()):
        log.info("seed 0: warmstart done")
    log.info("after")
    err = capsys.readouterr().err
    assert err.splitlines() == ["warning: seed 1: careful", "seed 0: warmstart done", "after"]


def test_eval_prints_no_raw_config_line(cli) -> None:
    res = cli("eval")
    assert res.rc == 0 and "config:" not in res.err and "config:" not in res.out


def test_demo_tables_fit_the_terminal() -> None:
    """Without a terminal the markdown is printed as it is; a narrower terminal gets column groups that fit it,
    every cell kept (an escaped pipe is a cell's text, not a column)."""
    from rbencore_nav.cli.demo_cmd import console_table

    md = "| Check | measured | bar | |\n|---|---|---|---|\n| a \\| b | 1.0% | >= 97 % | FAIL |"
    assert console_table(md) == md  # captured stdout is not a terminal
    narrow = console_table(md, width=30)
    assert max(map(len, narrow.splitlines())) <= 30
    assert all(cell in narrow for cell in ("a | b", "1.0%", ">= 97 %", "FAIL", "(continued)"))
