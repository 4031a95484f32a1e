"""How a driving action is written in the model's answer: in metres, or as the offset from constant velocity.

Formats (config ``data.action_format``, saved with every trained adapter in ``reasoner.json``):
    * ``metres`` (default, the paper's AV format): the six ego-frame waypoints in metres, as planned.
    * ``cv_offset``: each waypoint minus the constant-velocity extrapolation of the context's velocity, so the
      answer says how the plan departs from "keep going as now" (zero for a car that holds its speed and
      lane). A small model learns this form much more easily: it does not have to reproduce the distance
      travelled, which the context already determines.

The constant-velocity reference is read from the context text the model sees, never from hidden state:
Agent-Driver's ``Velocity (vx,vy): (a,b)`` line (metres per 0.5 s, the waypoint spacing), so waypoint ``k`` of
the reference is ``k * (a, b)``; when a context has no such line, the last point of its ``Historical
Trajectory`` (the position 0.5 s ago, ``p``) gives ``k * (-p)``. Rendering and parsing use the same reference,
so a parsed answer decodes to metres exactly up to the two printed decimals. Evaluation always scores metres.
"""

from __future__ import annotations

import re

import numpy as np

from rbencore_nav.core.records import DRIVING_HORIZON, Demonstration

ACTION_FORMATS = ("metres", "cv_offset")
_VELOCITY = re.compile(r"Velocity \(vx,vy\):\s*\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)")


def check_action_format(action_format: str, domain: str) -> None:
    """Refuse an unknown format, or ``cv_offset`` outside the driving domain.

    Raises:
        ValueError: With the valid choices.
    """
    if action_format not in ACTION_FORMATS:
        raise ValueError(f"unknown action format {action_format!r}; valid: {', '.join(ACTION_FORMATS)}")
    if action_format != "metres" and domain != "driving":
        raise ValueError(f"action format {action_format!r} is for driving only (domain {domain!r})")


def cv_reference(demo: Demonstration, n: int = DRIVING_HORIZON) -> np.ndarray:
    """The constant-velocity extrapolation of ``demo``'s context (module docstring).

    Args:
        demo: A driving demonstration whose context text has a ``Velocity (vx,vy)`` line or a
            ``Historical Trajectory``.
        n: Waypoints.

    Returns:
        ``(n, 2)`` ego-frame waypoints at 0.5 ... n * 0.5 s [m].

    Raises:
        ValueError: The context has neither line (the message names the demonstration).
    """
    k = np.arange(1, n + 1, dtype=np.float64)[:, None]
    m = _VELOCITY.search(demo.context.text or "")
    if m is not None:
        return k * np.array([float(m.group(1)), float(m.group(2))])[None, :]
    from rbencore_nav.encore.parse import bracketed_list, points_from_literal

    try:
        hist = points_from_literal(bracketed_list(demo.context.text or "", "Historical Trajectory"), 4)
    except ValueError as exc:
        raise ValueError(f"demonstration {demo.id!r}: action format 'cv_offset' needs a 'Velocity (vx,vy)' line or a "
                         f"'Historical Trajectory' in the context ({exc})") from None
    return k * -hist[-1][None, :]


def encode_action(action: np.ndarray, demo: Demonstration, action_format: str) -> np.ndarray:
    """The numbers written in the answer for ``action`` (metres) under ``action_format``.

    Args:
        action: ``(n, 2)`` ego-frame waypoints [m] (navigation: normalised image points, ``metres`` only).
        demo: The demonstration whose context defines the reference.
        action_format: One of :data:`ACTION_FORMATS`.

    Returns:
        ``(n, 2)`` float64 (a new array).
    """
    a = np.asarray(action, dtype=np.float64)
    if action_format == "metres":
        return a.copy()
    check_action_format(action_format, demo.domain)
    return a - cv_reference(demo, len(a))


def decode_action(values: np.ndarray, demo: Demonstration, action_format: str) -> np.ndarray:
    """Inverse of :func:`encode_action`: parsed answer numbers back to metres."""
    v = np.asarray(values, dtype=np.float64)
    if action_format == "metres":
        return v.copy()
    check_action_format(action_format, demo.domain)
    return v + cv_reference(demo, len(v))
