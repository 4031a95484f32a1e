"""Checks the recipe subcommands run before any data or model work: output folders usable, input files present."""

from __future__ import annotations

from pathlib import Path

from rbencore_nav.core.staging import check_output_dir


def check_run_dir(run_dir: str | Path, flag: str = "--run-dir") -> Path:
    """``run_dir`` as a path, refused (``ValueError`` naming it) when it cannot be written.

    An existing folder must itself be writable (a stage writes into it); otherwise its nearest existing
    ancestor must be (:func:`~rbencore_nav.core.staging.check_output_dir`).
    """
    import os

    path = check_output_dir(run_dir, flag)
    if path.is_dir() and not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the folder is not writable")
    return path


def check_inputs(**files: str | Path | None) -> None:
    """Refuse (``FileNotFoundError`` naming the option and path) any given input that is not a regular file."""
    for name, path in files.items():
        if path is not None and not Path(path).is_file():
            what = "is a folder" if Path(path).is_dir() else "does not exist"
            raise FileNotFoundError(f"--{name.replace('_', '-')} {path}: {what} (expected a file)")
