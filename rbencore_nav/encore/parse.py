"""Parsers for generated text: the planned trajectory and the reasoning primitives.

The trajectory parser follows the paper (App. D, "Evaluation Details"): an output that cannot be parsed is
replaced by a **stationary** trajectory (all zeros) so the evaluation is not biased by dropping samples, and the
failure is flagged and counted in every result. The action must follow its header (``Planned Trajectory:``):
a list elsewhere in the answer (e.g. the trajectory of a retrieved experience) is never taken as the action. Parsing is safe: a bracket-matched substring goes through
``ast.literal_eval`` (never ``eval``), and nothing in the input can raise out of :func:`parse_trajectory`.

Example:
    ``parse_trajectory("Planned Trajectory:\\n[(0.1,1.0), ..., (0.6,6.0)]")`` gives ``traj`` of shape (6, 2),
    ``parse_failed=False``; ``parse_trajectory("no idea")`` gives zeros, ``parse_failed=True``,
    ``reason="no 'Planned Trajectory:' header"``.
"""

from __future__ import annotations

import ast
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rbencore_nav.core.records import PrimitiveType, ReasoningTrace, parse_blocks
from rbencore_nav.encore.sequences import ACTION_HEADER

MAX_LIST_CHARS = 20_000  # longer bracketed substrings are rejected before literal_eval (cost / recursion guard)


@dataclass(frozen=True, eq=False)
class ParsedTrajectory:
    """Result of parsing one generated action.

    Attributes:
        traj: ``(n, 2)`` float64 waypoints in metres (driving frame: x right, y forward); all zeros (the
            stationary trajectory) when ``parse_failed``. Read-only.
        parse_failed: True when the text did not hold exactly ``n`` finite (x, y) pairs.
        reason: Why parsing failed ("" on success).
    """

    traj: np.ndarray
    parse_failed: bool
    reason: str = ""

    def __post_init__(self) -> None:
        traj = np.array(self.traj, dtype=np.float64)
        traj.setflags(write=False)
        object.__setattr__(self, "traj", traj)

    def to_dict(self) -> dict[str, Any]:
        return {"traj": self.traj.tolist(), "parse_failed": self.parse_failed, "reason": self.reason}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ParsedTrajectory:
        return cls(np.asarray(d["traj"], dtype=np.float64), bool(d["parse_failed"]), str(d.get("reason", "")))


def bracketed_list(text: str, header: str | None = None) -> str:
    """The substring from the first ``[`` (after the last ``header`` when present) to its matching ``]``.

    Args:
        text: Generated or annotated text.
        header: Optional marker (e.g. ``"Planned Trajectory:"``); when it occurs, the search starts after its
            last occurrence, so lists in the reasoning (e.g. an experience trajectory) are never picked up.

    Returns:
        The bracket-balanced substring including both brackets.

    Raises:
        ValueError: No ``[`` or no matching ``]``.
    """
    start_at = 0
    if header:
        idx = text.rfind(header)
        if idx >= 0:
            start_at = idx + len(header)
    start = text.find("[", start_at)
    if start < 0:
        raise ValueError("no '[' found")
    depth = 0
    for i in range(start, len(text)):
        ch = text[i]
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
            if depth == 0:
                return text[start:i + 1]
    raise ValueError("unclosed '['")


def points_from_literal(body: str, n: int) -> np.ndarray:
    """Convert a list literal such as ``"[(0.1,1.0), ...]"`` into an ``(n, 2)`` float64 array.

    Raises:
        ValueError: Not a literal, wrong number of points, a point that is not a numeric pair, or a
            non-finite value. The message says which.
    """
    if len(body) > MAX_LIST_CHARS:
        raise ValueError(f"list literal too long ({len(body)} chars)")
    try:
        value = ast.literal_eval(body)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError) as exc:
        raise ValueError(f"not a literal list of points ({type(exc).__name__})") from None
    if not isinstance(value, (list, tuple)):
        raise ValueError("not a list of points")
    if len(value) != n:
        raise ValueError(f"expected {n} points, got {len(value)}")
    out = np.empty((n, 2), dtype=np.float64)
    for i, point in enumerate(value):
        if not isinstance(point, (list, tuple)) or len(point) != 2:
            raise ValueError(f"point {i} is not an (x, y) pair")
        for j, v in enumerate(point):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"point {i} has a non-numeric coordinate")
            try:
                fv = float(v)
            except OverflowError:
                fv = math.inf
            if not math.isfinite(fv):
                raise ValueError(f"point {i} has a non-finite coordinate")
            out[i, j] = fv
    return out


def parse_trajectory(text: str, n: int = 6, domain: str = "driving") -> ParsedTrajectory:
    """Parse a generated action into ``n`` waypoints; never raises on any text.

    Args:
        text: The model output (whole prior completion or only its action part).
        n: Required number of points (6 for driving).
        domain: Selects the action header that must precede the list (``"Planned Trajectory:"`` for driving;
            the list after its LAST occurrence is parsed).

    Returns:
        The parsed trajectory, or zeros ``(n, 2)`` with ``parse_failed=True`` and the reason.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not isinstance(text, str):
        return ParsedTrajectory(np.zeros((n, 2)), True, f"not a string ({type(text).__name__})")
    header = ACTION_HEADER.get(domain)
    if header is None:
        raise KeyError(f"unknown domain {domain!r}; valid: {', '.join(ACTION_HEADER)}")
    if header not in text:
        return ParsedTrajectory(np.zeros((n, 2)), True, f"no {header!r} header")
    try:
        body = bracketed_list(text, header)
        traj = points_from_literal(body, n)
    except ValueError as exc:
        return ParsedTrajectory(np.zeros((n, 2)), True, str(exc))
    return ParsedTrajectory(traj, False, "")


def parse_reasoning(text: str, types: Sequence[PrimitiveType], domain: str = "driving") -> ReasoningTrace:
    """Parse the reasoning part of generated text into a trace (primitive-frequency statistics).

    Parsing stops at the domain's action header; tags may start anywhere; unknown text is ignored; a
    repeated primitive keeps its first occurrence.
    """
    if domain not in ACTION_HEADER:
        raise KeyError(f"unknown domain {domain!r}; valid: {', '.join(ACTION_HEADER)}")
    return ReasoningTrace(tuple(parse_blocks(text, types, stop=ACTION_HEADER[domain])))


def count_parse_failures(results: Iterable[ParsedTrajectory]) -> int:
    """Number of failed parses among ``results``."""
    return sum(1 for r in results if r.parse_failed)


def parse_failure_summary(results: Iterable[ParsedTrajectory]) -> dict[str, Any]:
    """``{"n", "n_failed", "failed_fraction", "reasons": {reason: count}}`` for reporting beside every result."""
    results = list(results)
    reasons = Counter(r.reason for r in results if r.parse_failed)
    n_failed = sum(reasons.values())
    return {"n": len(results), "n_failed": n_failed,
            "failed_fraction": (n_failed / len(results)) if results else float("nan"),
            "reasons": dict(sorted(reasons.items()))}
