"""Output folders: checked before any work starts, written as one transaction at the end.

* :func:`check_output_dir` fails fast (``ValueError``, exit code 2 in the CLI) when a folder cannot be used:
  a path under a regular file, a regular file where the folder should be, or an ancestor that is not writable.
* :class:`StagedOutputs` collects every result file of a command in a hidden temporary folder on the same
  file system (inside the destination when it exists, else in its nearest existing ancestor) and
  :meth:`StagedOutputs.commit` moves them into place together. Files that are replaced are first moved aside;
  when a move fails the new files are removed and the old ones restored, so a failure never leaves a partial
  set (one new CSV next to an old summary). New files get the process umask (plain ``open``).
* :func:`staged_folder` does the same for a whole folder written by a library (an adapter's
  ``save_pretrained``): written aside, renamed into place only when complete, with umask modes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

from rbencore_nav.core.provenance import umask_mode, write_text_synced

logger = logging.getLogger(__name__)

_PREFIX = ".rbencore-staging-"


def _existing_ancestor(path: Path) -> Path:
    anc = path
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    return anc


def check_output_dir(folder: str | Path, flag: str = "--out") -> Path:
    """Check that ``folder`` exists as a writable folder or can be created.

    Args:
        folder: The output folder.
        flag: The option that named it, for the message.

    Returns:
        ``folder`` as a path.

    Raises:
        ValueError: ``folder`` is a regular file, lies under a regular file, or its nearest existing ancestor is
            not a writable folder.
    """
    folder = Path(folder)
    anc = _existing_ancestor(folder)
    if not anc.is_dir():
        where = "is a regular file" if anc == folder else f"is under the regular file {anc}"
        raise ValueError(f"{flag} {folder}: {where}, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {folder}: {anc} is not writable")
    return folder


class StagedOutputs:
    """Result files staged in a temporary folder and moved into ``dest`` together by :meth:`commit`.

    Use as a context manager; leaving the block without :meth:`commit` (e.g. on an exception) discards
    everything staged. Example::

        with StagedOutputs(out) as stage:
            stage.write_text("summary.json", text)
            stage.commit()
    """

    def __init__(self, dest: str | Path) -> None:
        self.dest = Path(dest)
        self.names: list[str] = []
        self._tmp: Path | None = None
        self._keep = False

    def __enter__(self) -> StagedOutputs:
        base = self.dest if self.dest.is_dir() else _existing_ancestor(self.dest.parent)
        self._tmp = Path(tempfile.mkdtemp(prefix=_PREFIX, dir=base))
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._tmp is not None and not self._keep:
            shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None

    def write_text(self, name: str, text: str) -> Path:
        """Stage ``text`` as ``dest/name`` (``name`` is a plain file name)."""
        if self._tmp is None:
            raise RuntimeError("StagedOutputs.write_text outside the with block")
        if Path(name).name != name or name in self.names:
            raise ValueError(f"staged file name {name!r} is not a plain, new file name")
        try:
            write_text_synced(self._tmp / name, text)
        except OSError as exc:  # e.g. ENOSPC: name the destination, not the hidden staging file
            raise OSError(exc.errno, f"could not write {self.dest / name}: {exc.strerror or exc}") from None
        self.names.append(name)
        return self.dest / name

    def commit(self) -> list[Path]:
        """Move every staged file into ``dest`` (created if needed); all or nothing.

        Returns:
            The destination paths, in staging order.
        """
        if self._tmp is None:
            raise RuntimeError("StagedOutputs.commit outside the with block")
        self.dest.mkdir(parents=True, exist_ok=True)
        backup = self._tmp / ".replaced"
        backup.mkdir()
        moved: list[str] = []
        saved: list[str] = []
        try:
            for name in self.names:
                target = self.dest / name
                if target.exists():
                    os.replace(target, backup / name)
                    saved.append(name)
                os.replace(self._tmp / name, target)
                moved.append(name)
        except OSError:
            self._rollback(moved, saved, backup)
            raise
        return [self.dest / n for n in self.names]

    def _rollback(self, moved: list[str], saved: list[str], backup: Path) -> None:
        for name in moved:
            (self.dest / name).unlink(missing_ok=True)
        for name in saved:
            try:
                os.replace(backup / name, self.dest / name)
            except OSError as exc:  # keep the staging folder: it holds the only copy of the old file
                self._keep = True
                logger.error("could not restore %s from %s (%s); the old file is kept there", self.dest / name,
                             backup / name, exc)


def apply_umask(folder: str | Path) -> None:
    """Give ``folder`` and the regular files directly inside it the modes the process umask gives new ones.

    Some writers ignore the umask (safetensors writes weights 0600, ``tempfile.mkdtemp`` makes 0700 folders);
    every output of this package follows the umask like a plain ``open``.
    """
    folder = Path(folder)
    os.chmod(folder, umask_mode(0o777))
    for f in folder.iterdir():
        if f.is_file() and not f.is_symlink():
            os.chmod(f, umask_mode())


def _os_error(exc: BaseException) -> OSError | None:
    """``exc`` as an ``OSError`` when it is one or wraps one (safetensors reports ``... (os error 28)``)."""
    if isinstance(exc, OSError):
        return exc
    m = re.search(r"os error (\d+)", str(exc))
    return OSError(int(m.group(1)), os.strerror(int(m.group(1)))) if m else None


@contextlib.contextmanager
def staged_folder(dest: str | Path) -> Iterator[Path]:
    """A fresh hidden sibling folder that replaces ``dest`` (a folder) when the ``with`` block succeeds.

    The block writes into the yielded folder; on success its modes follow the umask (:func:`apply_umask`) and it
    is renamed to ``dest`` (an old ``dest`` is moved aside first and removed after). On any exception the staged
    folder is removed and ``dest`` is left as it was, so a full disk never leaves a partial folder. An I/O error
    (also one wrapped by a library, e.g. safetensors' ``os error 28``) is re-raised as an ``OSError`` naming
    ``dest`` (exit 2 in the CLI).

    Yields:
        The staging folder (same parent as ``dest``, so relative paths computed for ``dest`` hold there).
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.staging-", dir=dest.parent))
    try:
        yield tmp
        apply_umask(tmp)
        _swap_in(tmp, dest)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        err = _os_error(exc) if isinstance(exc, Exception) else None
        if err is None:
            raise
        raise OSError(err.errno, f"could not write {dest}: {err.strerror or err}; nothing was left there "
                                 "(the previous contents, if any, are unchanged)") from None


def _swap_in(tmp: Path, dest: Path) -> None:
    if not dest.exists():
        os.replace(tmp, dest)
        return
    old = dest.with_name(f".{dest.name}.replaced-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(dest, old)
    try:
        os.replace(tmp, dest)
    except OSError:
        os.replace(old, dest)
        raise
    shutil.rmtree(old, ignore_errors=True)
