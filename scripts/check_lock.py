"""Check that an environment holds exactly the locked packages: ``pip freeze --all`` equals the lock files.

Usage: ``python scripts/check_lock.py [--prune] PYTHON LOCK [LOCK ...]``: PYTHON is the environment's interpreter
(its pip runs as ``PYTHON -m pip``); the editable project itself is left out. Exit 0 when every locked
``name==version`` is installed and nothing else is, 1 otherwise (the differences are printed), 2 on bad usage.
``--prune`` first uninstalls what is installed but not locked (a package an older lock had), so that an existing
environment follows a lock that dropped a package; `make setup` uses it on ``.venv``.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def normalise(name: str) -> str:
    """The PEP 503 normalised project name (``Jinja2`` and ``jinja2``, ``typing_extensions`` and ``typing-extensions``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_pins(lines: list[str]) -> dict[str, str]:
    """``{normalised name: version}`` of every ``name==version`` line (lock or ``pip freeze`` output)."""
    pins = {}
    for line in lines:
        m = _PIN.match(line.strip())
        if m:
            pins[normalise(m.group(1))] = m.group(2)
    return pins


def differences(installed: dict[str, str], locked: dict[str, str]) -> list[str]:
    """One line per package whose installed version differs from the lock, or that only one of them has."""
    out = []
    for name in sorted(set(installed) | set(locked)):
        have, want = installed.get(name), locked.get(name)
        if have != want:
            out.append(f"{name}: installed {have or '-'}, locked {want or '-'}")
    return out


def _freeze(python: str) -> dict[str, str]:
    out = subprocess.run([python, "-m", "pip", "freeze", "--all", "--exclude-editable"], check=True,
                         capture_output=True, text=True).stdout
    return read_pins(out.splitlines())


def main(argv: list[str]) -> int:
    """Compare ``PYTHON -m pip freeze --all --exclude-editable`` with the union of the lock files."""
    prune = bool(argv) and argv[0] == "--prune"
    argv = argv[1:] if prune else argv
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    python, locks = argv[0], [Path(p) for p in argv[1:]]
    locked: dict[str, str] = {}
    for lock in locks:
        locked.update(read_pins(lock.read_text(encoding="utf-8").splitlines()))
    installed = _freeze(python)
    extra = sorted(set(installed) - set(locked))
    if prune and extra:
        print(f"{python}: removing packages that are not locked: {', '.join(extra)}")
        subprocess.run([python, "-m", "pip", "uninstall", "-q", "-y", *extra], check=True)
        installed = _freeze(python)
    diff = differences(installed, locked)
    if diff:
        print(f"{python}: pip freeze differs from {', '.join(map(str, locks))}:", *diff, sep="\n  ")
        return 1
    print(f"{python}: pip freeze is exactly {', '.join(map(str, locks))} ({len(locked)} packages)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
