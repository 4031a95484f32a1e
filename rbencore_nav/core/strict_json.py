"""Strict reading of JSON / JSON-lines evaluation inputs: every error names the file (and line).

Rules (the same for predictions, GT ``bundle.json`` and annotation files):

* the file must be UTF-8 text without a byte-order mark; a BOM, a NUL byte (binary data) or an invalid UTF-8
  sequence is a ``ValueError`` naming the file and the byte offset;
* an object with a repeated key is a ``ValueError`` naming the file, the key and (when it can be located) the
  line, instead of silently keeping the last value as :func:`json.loads` does;
* ``NaN`` / ``Infinity`` literals are parsed (our own ``predict`` writes them for failed rows); the loaders count
  such values as invalid rows, they never score them.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

UTF8_BOM = b"\xef\xbb\xbf"


class DuplicateKeyError(ValueError):
    """A JSON object repeats a key (raised by :func:`unique_pairs`)."""

    def __init__(self, key: str) -> None:
        super().__init__(f"duplicate key {key!r}")
        self.key = key


def unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` that rejects repeated keys with :class:`DuplicateKeyError`."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(key)
        out[key] = value
    return out


DECODER = json.JSONDecoder(object_pairs_hook=unique_pairs)


def read_text(path: str | Path, what: str = "JSON") -> str:
    """The UTF-8 text of ``path``; a BOM, binary data or invalid UTF-8 is a ``ValueError`` naming the file.

    Args:
        path: The file.
        what: What the file should hold, for the message (``"JSON"``, ``"JSON lines"``, ...).

    Returns:
        The decoded text.
    """
    p = Path(path)
    data = p.read_bytes()
    if data.startswith(UTF8_BOM):
        raise ValueError(f"{p}: starts with a UTF-8 byte-order mark (BOM); save it as UTF-8 without a BOM")
    nul = data.find(b"\x00")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise ValueError(f"{p}:{line}: binary data (NUL byte at offset {nul}); expected a {what} text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ValueError(f"{p}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                         f"expected a {what} text file") from None


def line_of_duplicate(text: str, key: str, start: int = 0) -> int | None:
    """1-based line (in ``text``) of the second ``"key":`` occurrence from ``start`` on (None when not found)."""
    pattern = re.compile(re.escape(json.dumps(key)) + r"\s*:")
    hits = [m.start() for m in pattern.finditer(text, start)]
    return text.count("\n", 0, hits[1]) + 1 if len(hits) > 1 else None


def loads(text: str, where: str, *, one_line: bool = False) -> Any:
    """Parse one JSON document strictly (duplicate keys rejected).

    Args:
        text: The document.
        where: Message prefix (the file, or ``file:line`` for one JSON-lines row).
        one_line: ``text`` is one line of a JSON-lines file (``where`` already holds the line number).

    Returns:
        The parsed value.
    """
    try:
        return DECODER.decode(text)
    except DuplicateKeyError as exc:
        line = None if one_line else line_of_duplicate(text, exc.key)
        at = "" if line is None else f":{line}"
        raise ValueError(f"{where}{at}: duplicate key {exc.key!r} (keys must be unique; a plain JSON reader "
                         "would silently keep the last value)") from None
    except json.JSONDecodeError as exc:
        if not text.strip():
            raise ValueError(f"{where}: empty file, expected JSON") from None
        at = f" at column {exc.colno}" if one_line else ""
        pos = "" if one_line else f":{exc.lineno}:{exc.colno}"
        raise ValueError(f"{where}{pos}: invalid JSON ({exc.msg}{at})") from None
    except RecursionError:
        raise ValueError(f"{where}: JSON nested too deeply (more than about {sys.getrecursionlimit()} levels of "
                         "arrays / objects)") from None


def load_json(path: str | Path) -> Any:
    """Read a JSON file strictly (:func:`read_text` + :func:`loads`)."""
    return loads(read_text(path, "JSON"), str(path))


def iter_jsonl(path: str | Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """Yield ``(line number, object)`` for every non-blank line of a JSON-lines file: the one JSONL reader.

    Lines are split at ``\\n`` only (a JSON string may hold U+2028 or a form feed, which :meth:`str.splitlines`
    would split at) and numbered as an editor numbers them, blank lines included. The file is read line by line,
    with the checks of :func:`read_text` (no BOM, no NUL byte, UTF-8). Every non-blank line must be one JSON
    object; invalid JSON, a repeated key or a non-object names the file and line.
    """
    p = Path(path)
    offset = 0
    with open(p, "rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            line = _decode_line(p, raw, lineno, offset)
            offset += len(raw)
            if not line.strip():
                continue
            row = loads(line, f"{p}:{lineno}", one_line=True)
            if not isinstance(row, dict):
                raise ValueError(f"{p}:{lineno}: expected a JSON object per line, got {type(row).__name__}")
            yield lineno, row


def _decode_line(p: Path, raw: bytes, lineno: int, offset: int) -> str:
    """One JSON-lines line as text, refused as :func:`read_text` refuses a file (``offset``: its first byte)."""
    if offset == 0 and raw.startswith(UTF8_BOM):
        raise ValueError(f"{p}: starts with a UTF-8 byte-order mark (BOM); save it as UTF-8 without a BOM")
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise ValueError(f"{p}:{lineno}: binary data (NUL byte at offset {offset + nul}); expected a JSON lines "
                         "text file")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}:{lineno}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {offset + exc.start}); "
                         "expected a JSON lines text file") from None
