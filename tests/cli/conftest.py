"""Shared helpers of the CLI tests: run ``rbencore-nav`` in-process and capture exit code, stdout and stderr."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pytest

from rbencore_nav.cli.main import main


@dataclass(frozen=True)
class CliResult:
    """Exit code and captured output of one in-process ``rbencore-nav`` call."""

    rc: int
    out: str
    err: str


@pytest.fixture
def cli(capsys: pytest.CaptureFixture) -> Callable[..., CliResult]:
    """``cli(*argv) -> CliResult``; an argparse usage error (``SystemExit``) gives its code like the process."""

    def run(*argv: object) -> CliResult:
        capsys.readouterr()
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else -1
        cap = capsys.readouterr()
        return CliResult(rc, cap.out, cap.err)

    return run
