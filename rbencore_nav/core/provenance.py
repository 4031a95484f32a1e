"""Provenance for every artifact (package versions, git SHA, config hash), the one cache-validity rule and the atomic
file writes.

Cache validity (:func:`check_cache`): a cached artifact (a trained stage, a refine run, a converted data folder, an
evaluation) is valid for the current inputs when the record written beside it holds the content hash of exactly
the identity the current inputs give (``{"config": identity, "config_hash": config_hash(identity)}``,
:func:`identity_record`). Nothing else (file times, folder names, single fields) decides reuse."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import subprocess
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav import __version__

_PACKAGES = ("numpy", "scipy", "scikit-image", "torch", "transformers", "peft", "accelerate", "trl",
             "gymnasium", "highway-env")


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages that can change our numbers (None when absent)."""
    out: dict[str, str | None] = {"rbencore-nav": __version__}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_sha(path: str | Path | None = None) -> str | None:
    """The git commit of the source tree (with ``-dirty`` when modified), or None outside git."""
    cwd = Path(path) if path else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha


def config_hash(config: Any) -> str:
    """Stable short hash of a JSON-serialisable config."""
    blob = json.dumps(config, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def file_digest(path: str | Path) -> str:
    """SHA-256 (16 hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def dict_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested mappings."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out: list[str] = []
        for k in sorted(set(a) | set(b), key=str):
            out += dict_diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if a == b else [prefix or "<root>"]


def identity_record(identity: Any) -> dict[str, Any]:
    """The fields that make a record file the stamp of a cached artifact: ``{"config": identity, "config_hash":
    config_hash(identity)}`` (merge them into the record written beside the artifact)."""
    return {"config": identity, "config_hash": config_hash(identity)}


@dataclass(frozen=True)
class CacheCheck:
    """What :func:`check_cache` found.

    Attributes:
        path: The record file.
        identity: The identity the current inputs give (JSON-serialisable).
        record: The record file's content (None when there is no such file).
    """

    path: Path
    identity: Any
    record: Mapping[str, Any] | None

    @property
    def valid(self) -> bool:
        """The record holds the content hash of :attr:`identity`: the cached artifact may be reused."""
        return self.record is not None and self.record.get("config_hash") == config_hash(self.identity)

    @property
    def stale(self) -> bool:
        """A record exists but was made from other inputs."""
        return self.record is not None and not self.valid

    def changes(self, limit: int = 8) -> list[str]:
        """Dotted keys of the identity that differ from the recorded one (at most ``limit``)."""
        old = self.record.get("config", {}) if self.record is not None else {}
        return dict_diff(old, self.identity)[:limit]


def check_cache(record_file: str | Path, identity: Any) -> CacheCheck:
    """The one cache-validity rule (module docstring): read ``record_file`` and compare its ``config_hash`` with the
    content hash of ``identity``.

    Args:
        record_file: The record written beside a cached artifact (``stage.json``, ``eval.json``, a data stamp).
        identity: What the artifact must have been made from (JSON-serialisable).

    Returns:
        The :class:`CacheCheck` (``valid``, ``stale``, ``changes()``).

    Raises:
        ValueError: The record file is not a JSON object (named).
    """
    path = Path(record_file)
    if not path.is_file():
        return CacheCheck(path, identity, None)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a JSON record ({exc}); delete it to rebuild what it describes") from None
    if not isinstance(record, Mapping):
        raise ValueError(f"{path}: expected a JSON object, got {type(record).__name__}; delete it to rebuild")
    return CacheCheck(path, identity, record)


def env_block(config: Any = None) -> dict[str, Any]:
    """The ``env`` block every results JSON carries."""
    return {"versions": package_versions(), "git_sha": git_sha(),
            "config_hash": config_hash(config) if config is not None else None}


def umask_mode(base: int = 0o666) -> int:
    """``base`` with the process umask applied: the mode ``open()`` would give a new file.

    ``tempfile.mkstemp`` always creates 0600 files, so :func:`atomic_write` chmods its temp file to this.
    """
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def write_text_synced(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` as UTF-8 (no newline translation) and ``fsync`` it before returning."""
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write(path: str | Path, write: Callable[[Path], Any], *, suffix: str = ".tmp") -> Path:
    """Create or replace ``path`` atomically: the one atomic-write helper of the package.

    ``write(tmp)`` fills a hidden temporary file in the same folder (``.<name>.XXXX<suffix>``); it then gets the
    mode ``open()`` would give (:func:`umask_mode`) and is renamed over ``path``. On any error the temporary file
    is removed and ``path`` is left as it was.

    Args:
        path: Destination file (its folder is created).
        write: Called once with the temporary path; writes the whole content there.
        suffix: Ending of the temporary name (some writers, e.g. ``np.savez``, add an extension otherwise).

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`), synced to disk, mode from the umask."""
    return atomic_write(path, lambda tmp: write_text_synced(tmp, text))


def atomic_write_json(path: str | Path, obj: Any, *, allow_nan: bool = True, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON (indented, one value a line) atomically, with a final newline: the one JSON writer.

    Args:
        path: Destination file.
        obj: JSON-serialisable object (numpy arrays / scalars, sets and paths are converted).
        allow_nan: When False a NaN / infinity anywhere is a ``ValueError`` instead of a bare ``NaN`` token,
            which strict JSON readers reject; result writers clean such values to null first.
        indent: Spaces per nesting level (None: the whole document on one line).

    Returns:
        ``path``.
    """
    return atomic_write_text(path, json_text(obj, allow_nan=allow_nan, indent=indent))


def json_text(obj: Any, *, allow_nan: bool = True, indent: int | None = 2) -> str:
    """The text :func:`atomic_write_json` writes (for a file written inside a transaction, e.g.
    :class:`~rbencore_nav.core.staging.StagedOutputs`): ``obj`` as JSON with a final newline.

    Args:
        obj: JSON-serialisable object (numpy arrays / scalars, sets and paths are converted).
        allow_nan: When False a NaN / infinity anywhere is a ``ValueError``.
        indent: Spaces per nesting level (None: one line).
    """
    return json.dumps(obj, indent=indent, sort_keys=False, default=_json_default, allow_nan=allow_nan) + "\n"


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if np is not None:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
