"""The exit-code contract: 0 ok, 1 threshold, 2 bad input / usage / missing extra, 3 internal error; ``-v`` anywhere;
no traceback without it; a closed stdout ends quietly."""

from __future__ import annotations

import argparse
import errno
import subprocess
import sys
from pathlib import Path

import pytest

from rbencore_nav.cli import contract, list_metrics_cmd
from rbencore_nav.cli.main import build_parser

REPO = Path(__file__).resolve().parents[2]


def _raising(exc: BaseException):
    def run(args: argparse.Namespace) -> int:
        raise exc
    return run


@pytest.mark.parametrize(("exc", "rc", "line"), [
    (RuntimeError("boom"), 3, "rbencore-nav list-metrics: internal error: RuntimeError: boom (-v for the traceback)"),
    (TypeError("bad\noperand"), 3, "internal error: TypeError: bad operand (-v for the traceback)"),
    (ZeroDivisionError(), 3, "internal error: ZeroDivisionError: ZeroDivisionError (-v for the traceback)"),
    (ModuleNotFoundError("No module named 'rbencore_nav.nope'", name="rbencore_nav.nope"), 3,
     "internal error: ModuleNotFoundError: No module named 'rbencore_nav.nope'"),
    (ValueError("x.json:3: field 'y' bad"), 2, "rbencore-nav list-metrics: error: x.json:3: field 'y' bad"),
    (KeyError("split.json: no split 'val'"), 2, "error: split.json: no split 'val'"),
    (OSError(errno.ENOSPC, "No space left on device", "out/a.csv"), 2,
     "error: [Errno 28] No space left on device: 'out/a.csv'"),
    (PermissionError("p.pkl is a pickle"), 2, "error: p.pkl is a pickle"),
    (SystemExit("usage: rbencore-nav sim closed-loop ..."), 2, "error: usage: rbencore-nav sim closed-loop ..."),
    (ImportError("--dataroot needs nuscenes-devkit (optional extra 'nuscenes')"), 2,
     "error: --dataroot needs nuscenes-devkit"),
    (ModuleNotFoundError("No module named 'torch'", name="torch"), 2,
     "error: missing optional dependency 'torch'; install it with: pip install \"rbencore-nav[engine]\""),
    (KeyboardInterrupt(), 130, "rbencore-nav list-metrics: interrupted"),
])
def test_every_exception_maps_to_a_code_and_one_line(cli, monkeypatch, exc, rc, line) -> None:
    monkeypatch.setattr(list_metrics_cmd, "run", _raising(exc))
    res = cli("list-metrics")
    assert res.rc == rc
    assert res.err.count("\n") == 1 and line in res.err and "Traceback" not in res.err


def test_yaml_syntax_error_is_bad_input(cli, monkeypatch, tmp_path: Path) -> None:
    import yaml

    (tmp_path / "c.yaml").write_text("model:\n  name: [unclosed\n")

    def run(args: argparse.Namespace) -> int:
        yaml.safe_load((tmp_path / "c.yaml").read_text())
        return 0

    monkeypatch.setattr(list_metrics_cmd, "run", run)
    res = cli("list-metrics")
    assert res.rc == 2 and res.err.startswith("rbencore-nav list-metrics: error: while parsing a flow sequence")
    assert res.err.count("\n") == 1 and "line 2" in res.err


@pytest.mark.parametrize("argv", [("-v", "list-metrics"), ("list-metrics", "-v"), ("list-metrics", "--verbose"),
                                  ("-v", "list-metrics", "-v")])
def test_verbose_anywhere_adds_the_traceback(cli, monkeypatch, argv) -> None:
    monkeypatch.setattr(list_metrics_cmd, "run", _raising(RuntimeError("boom")))
    res = cli(*argv)
    assert res.rc == 3 and res.err.startswith("Traceback (most recent call last):")
    assert res.err.splitlines()[-1] == "rbencore-nav list-metrics: internal error: RuntimeError: boom"


def test_verbose_after_a_nested_subcommand(cli, monkeypatch, tmp_path: Path) -> None:
    from rbencore_nav.cli.convert import nuscenes as convert_nuscenes

    monkeypatch.setattr(convert_nuscenes, "run", _raising(RuntimeError("deep")))
    args = ("convert", "nuscenes", "--annotations", "a.json", "--out", tmp_path)
    quiet = cli(*args)
    assert quiet.rc == 3 and quiet.err == ("rbencore-nav convert nuscenes: internal error: RuntimeError: deep "
                                           "(-v for the traceback)\n")
    loud = cli(*args, "-vv")
    assert loud.rc == 3 and "Traceback" in loud.err and "RuntimeError: deep" in loud.err


def test_verbosity_counts_across_levels() -> None:
    from rbencore_nav.cli.main import verbosity

    parser = build_parser()
    assert verbosity(parser.parse_args(["-v", "convert", "-v", "nuscenes", "-v", "--annotations", "a",
                                         "--out", "o"])) == 3
    assert verbosity(parser.parse_args(["eval", "-vv"])) == 2
    assert verbosity(parser.parse_args(["eval"])) == 0


def test_help_documents_the_contract(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "exit codes:" in out
    for code in ("0  success", "1  the command ran but the result failed a threshold", "2  bad input or usage",
                 "3  internal error"):
        assert code in out


def test_no_command_prints_help_and_exits_2(cli) -> None:
    res = cli()
    assert res.rc == 2 and "usage: rbencore-nav" in res.out


@pytest.mark.parametrize(("text", "value"), [("0", 0.0), ("1", 1.0), ("0.25", 0.25), ("1e-3", 0.001)])
def test_unit_fraction_accepts_the_closed_interval(text: str, value: float) -> None:
    assert contract.unit_fraction(text) == value


@pytest.mark.parametrize("command", [("convert", "highway"), ("sim", "closed-loop")])
def test_missing_sim_extra_is_named_before_any_work(cli, monkeypatch, tmp_path: Path, command) -> None:
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # importlib.util.find_spec -> None: "not installed"
    res = cli(*command, "--out", tmp_path / "out")
    assert res.rc == 2
    assert res.err == ("rbencore-nav {}: error: missing optional dependency 'gymnasium'; install it with: "
                       "pip install \"rbencore-nav[sim]\"\n").format(command[0] if command[0] == "sim"
                                                                     else " ".join(command))
    assert not (tmp_path / "out").exists()


def test_missing_extra_raised_in_a_worker_process(cli, monkeypatch, tmp_path: Path) -> None:
    import importlib
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    import rbencore_nav.datasets.highway.convert as highway_data

    def generate(*args: object, **kwargs: object) -> None:
        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            pool.submit(importlib.import_module, "highway_env.not_installed_here").result()

    monkeypatch.setattr(highway_data, "generate_highway_demos", generate)
    res = cli("convert", "highway", "--out", tmp_path / "out", "--workers", "1")
    assert res.rc == 2 and res.err.count("\n") == 1
    assert "missing optional dependency 'highway_env'" in res.err and 'pip install "rbencore-nav[sim]"' in res.err


def _run_script(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` with the read end of its stdout closed before it writes (a reader that went away)."""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=REPO, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    proc.stdout.close()
    err = proc.stderr.read()
    proc.stderr.close()
    return subprocess.CompletedProcess(proc.args, proc.wait(timeout=60), b"", err)


@pytest.mark.parametrize("code", [
    "from rbencore_nav.cli.main import entrypoint; import sys; sys.argv = ['rbencore-nav', 'list-metrics', '--json']; "
    "entrypoint()",
    # 400 kB: the write inside the command itself hits the closed pipe, not only the final flush
    "import sys; from rbencore_nav.cli import list_metrics_cmd as m; "
    "m.render_metric_list = lambda as_json=False: 'x' * 400000; from rbencore_nav.cli.main import entrypoint; "
    "sys.argv = ['rbencore-nav', 'list-metrics']; entrypoint()",
], ids=["final_flush", "during_command"])
def test_closed_stdout_exits_quietly(code: str) -> None:
    done = _run_script(code)
    assert done.returncode == 0 and done.stderr == b""


def test_pipe_into_head() -> None:
    cmd = f"set -o pipefail; {sys.executable} -m rbencore_nav.cli.main list-metrics --json | head -1"
    done = subprocess.run(["bash", "-c", cmd], cwd=REPO, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout == "[\n" and done.stderr == ""
