"""Check that an environment holds exactly the locked packages: ``pip freeze --all`` equals the lock files.

Usage: ``python scripts/check_lock.py PYTHON LOCK [LOCK ...]``: PYTHON is the environment's interpreter (its pip
runs as ``PYTHON -m pip``); the editable project itself is left out. Exit 0 when every locked ``name==version``
is installed and nothing else is, 1 otherwise (the differences are printed), 2 on bad usage.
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


def main(argv: list[str]) -> int:
    """Compare ``PYTHON -m pip freeze --all --exclude-editable`` with the union of the lock files."""
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    python, locks = argv[0], [Path(p) for p in argv[1:]]
    locked: dict[str, str] = {}
    for lock in locks:
        locked.update(read_pins(lock.read_text(encoding="utf-8").splitlines()))
    freeze = subprocess.run([python, "-m", "pip", "freeze", "--all", "--exclude-editable"], check=True,
                            capture_output=True, text=True).stdout.splitlines()
    diff = differences(read_pins(freeze), locked)
    if diff:
        print(f"{python}: pip freeze differs from {', '.join(map(str, locks))}:", *diff, sep="\n  ")
        return 1
    print(f"{python}: pip freeze is exactly {', '.join(map(str, locks))} ({len(locked)} packages)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
