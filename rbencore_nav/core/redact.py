"""Secrets kept out of logs, messages and files: a process-wide list of values that are replaced by ``***``.

A component that reads a secret (the OpenAI-compatible VQA backend's API key) registers it with
:func:`register_secret`; :func:`redact` then removes it, and any ``Bearer`` token or ``Authorization`` /
``api-key`` header value, from a text. The CLI's console formatter and its error line pass through :func:`redact`,
and so do the VQA backend's messages, so a key that a server echoes back never reaches the console or a file.
"""

from __future__ import annotations

import re
import threading

MASK = "***"

_lock = threading.Lock()
_secrets: set[str] = set()

_BEARER = re.compile(r"(?i)\b(bearer\s+)[^\s\"',;}\]]+")
_HEADER_VALUE = re.compile(r"(?i)\b((?:proxy-)?authorization|x-api-key|api[-_]key)(\"?'?\s*[:=]\s*\"?'?)"
                           r"(?!\s*bearer\b)[^\s\"',;}\]]+")


def register_secret(value: str | None) -> None:
    """Add ``value`` to the secrets :func:`redact` removes (values shorter than 4 characters are ignored)."""
    if value and len(value) >= 4:
        with _lock:
            _secrets.add(value)


def redact(text: object, *, patterns: bool = True) -> str:
    """``str(text)`` with every registered secret replaced by ``***``.

    Args:
        text: Anything; its ``str`` is redacted.
        patterns: Also mask any ``Bearer`` token and ``Authorization`` / ``api-key`` header value (False for
            model answers, where only the registered secrets are removed).

    Returns:
        The redacted text.
    """
    out = str(text)
    with _lock:
        secrets = sorted(_secrets, key=len, reverse=True)
    for secret in secrets:
        out = out.replace(secret, MASK)
    if not patterns:
        return out
    out = _BEARER.sub(lambda m: m.group(1) + MASK, out)
    return _HEADER_VALUE.sub(lambda m: m.group(1) + m.group(2) + MASK, out)
