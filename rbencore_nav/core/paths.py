"""Paths read from data files stay inside their declared root, and ids map to file names one-to-one.

A path that comes from a data file (a nuScenes token pasted into ``<token>.jpg``, a demonstration's
``context.images``) is resolved, symlinks included, and must lie inside the folder it is declared relative to;
otherwise :func:`contained_path` raises :class:`ExternalPathError` naming the file, line and field, unless the
caller passes ``allow_external`` (the CLI's ``--allow-external-paths``).

:func:`safe_file_name` turns an arbitrary id into a file name that is safe on every file system and injective:
ids that sanitise to the same text (``scene/a`` and ``scene_a``) get different names through a hash suffix.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
HASH_CHARS = 10
"""Hex characters of SHA-256 appended to a sanitised id (40 bits: a collision needs ~10^6 ids to be likely)."""


class ExternalPathError(ValueError):
    """A path from a data file resolves outside its declared root (bad input, exit 2)."""


def contained_path(path: str | Path, root: str | Path, *, where: str, allow_external: bool = False) -> Path:
    """``path`` (a relative one against ``root``) fully resolved; it must lie inside ``root`` (also resolved).

    Args:
        path: The path as read from the data file.
        root: The folder the data file declares its paths relative to.
        where: The message prefix naming the data file, line and field (``"demos.jsonl:3: field 'x'"``).
        allow_external: Accept a path outside ``root`` (still resolved).

    Returns:
        The resolved absolute path.

    Raises:
        ExternalPathError: The path escapes ``root`` (``..``, an absolute path or a symlink pointing out), or is not
            a usable path (empty, NUL byte).
    """
    text = str(path)
    if not text or "\x00" in text:
        raise ExternalPathError(f"{where}: {text!r} is not a usable path")
    root_r = Path(root).resolve()
    p = Path(text)
    full = (p if p.is_absolute() else Path(root) / p).resolve()
    if allow_external or full == root_r or root_r in full.parents:
        return full
    raise ExternalPathError(f"{where}: {text} resolves to {full}, outside {root_r} (paths in data files must stay "
                            "inside their folder; --allow-external-paths reads it anyway)")


def safe_file_name(identifier: str, suffix: str = "") -> str:
    """A file-system-safe, injective file name for ``identifier``: ``<sanitised>-<hash><suffix>``.

    Args:
        identifier: Any id (sample id, token); may hold ``/``, ``..``, spaces or non-ASCII characters.
        suffix: Appended as is (e.g. ``".png"``).

    Returns:
        ``<at most 80 safe characters>-<HASH_CHARS hex chars of SHA-256(identifier)><suffix>``; two different
        ids give different names unless their hashes collide, which :class:`FileNameRegistry` detects.
    """
    safe = _UNSAFE.sub("_", identifier)[:80].lstrip(".") or "_"
    digest = hashlib.sha256(identifier.encode("utf-8")).hexdigest()[:HASH_CHARS]
    return f"{safe}-{digest}{suffix}"


class FileNameRegistry:
    """Checks that the ids written into one folder never share a file name (a :func:`safe_file_name` collision)."""

    def __init__(self) -> None:
        self._owner: dict[str, str] = {}

    def claim(self, name: str, identifier: str) -> str:
        """Record that ``identifier`` is stored as ``name``; ``ValueError`` when another id already holds it."""
        other = self._owner.setdefault(name, identifier)
        if other != identifier:
            raise ValueError(f"ids {other!r} and {identifier!r} map to the same file name {name!r}")
        return name
