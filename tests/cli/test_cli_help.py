"""Every subcommand has a working ``--help`` (a stray % in a help string crashes argparse)."""

from __future__ import annotations

import pytest

from rbencore_nav.cli.main import SUBCOMMANDS, build_parser, main


def test_every_subcommand_is_installed() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(SUBCOMMANDS)


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_help_exits_zero(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert name.split("-")[0] in capsys.readouterr().out


def test_no_command_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_version_and_python_m(capsys: pytest.CaptureFixture[str]) -> None:
    import subprocess
    import sys

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("rbencore-nav ")
    res = subprocess.run([sys.executable, "-m", "rbencore_nav", "--version"], capture_output=True, text=True,
                         check=False, timeout=120)
    assert res.returncode == 0 and res.stdout.startswith("rbencore-nav ")


def test_unrecognised_arguments_get_the_subcommands_usage(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["train", "--stage", "warmstart", "refine.k=8"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("usage: rbencore-nav train")
    assert "unrecognized arguments: refine.k=8 (config overrides are given as --set section.key=value)" in err
    with pytest.raises(SystemExit):
        main(["plot", "bev", "--gt", "g", "--out", "o", "extra"])
    assert "usage: rbencore-nav plot bev" in capsys.readouterr().err


def test_convert_highway_refuses_a_split_without_validation(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    assert main(["convert", "highway", "--out", str(tmp_path / "hw"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "1 episodes cannot hold 1 dev + 0 test episodes and a training one: record at least 2 episodes" in err
    assert main(["convert", "highway", "--out", str(tmp_path / "hw"), "--episodes", "4", "--dev-fraction", "0"]) == 2
    assert "no held-out episode" in capsys.readouterr().err
    assert not (tmp_path / "hw" / "demos.jsonl").exists()  # refused before any work
