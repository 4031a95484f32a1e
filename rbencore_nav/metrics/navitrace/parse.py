"""Parsing NaviTrace model answers into normalised points, and their conversion to pixels.

Conventions: ``docs/metrics.md`` (NaviTrace score).
"""

from __future__ import annotations

import json
import re

import numpy as np

# --------------------------------------------------------------------------------------------- parsing

_NUM_CHARS = r"[\d\s,.-]+"
_BRACKET_PATTERNS = (
    re.compile(rf"\[\s*\[{_NUM_CHARS}\]\s*(?:,\s*\[{_NUM_CHARS}\]\s*)*\]"),  # [[x, y], [x, y], ...]
    re.compile(rf"\(\s*\({_NUM_CHARS}\)\s*(?:,\s*\({_NUM_CHARS}\)\s*)*\)"),  # ((x, y), (x, y), ...)
)
_NUMBER = re.compile(r"-?\d+\.?\d*")


def _parse_bracketed(text: str) -> tuple[str, np.ndarray | None]:
    """First bracketed list of pairs: ``("ok", pts)``, ``("bad_json", None)`` or ``("no_match", None)``."""
    for pattern in _BRACKET_PATTERNS:
        match = pattern.search(text)  # the reference parses only the first match of each pattern
        if match is None:
            continue
        try:
            points = json.loads(match.group(0).replace("(", "[").replace(")", "]"))
        except ValueError:
            return "bad_json", None  # the reference returns [] here, without trying the fallback
        if all(isinstance(p, list) and len(p) == 2 for p in points):
            try:
                return "ok", np.array([[float(p[0]), float(p[1])] for p in points], dtype=np.float64)
            except OverflowError:
                return "bad_json", None
    return "no_match", None


def parse_trace(text: str | None) -> np.ndarray | None:
    """Parse a model answer the way EVAL's ``parse_trace`` does.

    Rules: the first ``[[x, y], ...]`` (or ``((x, y), ...)``) list of pairs; if none is found, every number in
    the text paired up when their count is even (and at least 2); otherwise invalid. A matched list that is
    not valid JSON is invalid (no fallback), as in the reference.

    Args:
        text: The raw model answer.

    Returns:
        ``(n, 2)`` float64 normalised ``(x, y)`` points, or None when the answer is invalid.
    """
    if text is None:
        return None
    status, points = _parse_bracketed(str(text))
    if status != "no_match":
        return points
    numbers = _NUMBER.findall(str(text))
    if len(numbers) >= 2 and len(numbers) % 2 == 0:
        return np.array([float(v) for v in numbers], dtype=np.float64).reshape(-1, 2)
    return None


def parse_trace_strict(text: str | None) -> np.ndarray | None:
    """``navitrace-strict`` parser: only a bracketed list of pairs counts (no number-pairing fallback)."""
    if text is None:
        return None
    status, points = _parse_bracketed(str(text))
    return points if status == "ok" else None


def to_pixels(trace_norm: np.ndarray, width: int, height: int) -> np.ndarray:
    """Normalised ``(x, y)`` in [0, 1] to integer pixels as the reference does: ``int(x * W)``, ``int(y * H)``.

    ``int()`` truncates toward zero and nothing is clipped, so points outside the image are kept.

    Args:
        trace_norm: ``(n, 2)`` normalised points (x = col / W, y = row / H).
        width: Image width W in pixels (PIL ``size[0]``).
        height: Image height H in pixels.

    Returns:
        ``(n, 2)`` int64 pixel points ``(x, y)``.
    """
    pts = np.asarray(trace_norm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"to_pixels: trace must have shape (n, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("to_pixels: trace has a non-finite coordinate")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"to_pixels: image size must be positive, got {width}x{height}")
    scaled = pts * np.array([float(int(width)), float(int(height))])
    return np.trunc(scaled).astype(np.int64)

