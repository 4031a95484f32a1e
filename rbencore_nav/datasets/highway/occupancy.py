"""Planning-metric occupancy from simulated vehicles' future boxes (via ``metrics.planning.occupancy``)."""

from __future__ import annotations

import numpy as np

from rbencore_nav.core.records import DRIVING_HORIZON

MAX_RANGE_M = 60.0
"""Boxes whose centre is farther than this (in x or y) cannot touch the 100 m x 100 m grid."""


def boxes_to_occupancy(boxes: np.ndarray) -> np.ndarray:
    """Rasterise future boxes into the UniAD-layout grid.

    Args:
        boxes: ``(6, M, 5)`` per future step and vehicle: ``x, y`` centre in the ego frame (x right, y forward)
            [m], ``yaw`` from the forward axis towards +x [rad], ``length``, ``width`` [m].

    Returns:
        ``(6, 200, 200)`` uint8 occupancy of future steps 1..6 (see ``rbencore_nav.metrics.planning.occupancy``).
    """
    from rbencore_nav.metrics.planning.occupancy import occupancy_from_boxes

    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 3 or b.shape[0] != DRIVING_HORIZON or b.shape[2] != 5:
        raise ValueError(f"future boxes must have shape ({DRIVING_HORIZON}, M, 5), got {b.shape}")
    frames = []
    for step in b:
        near = step[(np.abs(step[:, 0]) < MAX_RANGE_M) & (np.abs(step[:, 1]) < MAX_RANGE_M)]
        # metric-frame yaw is counter-clockwise from +x; ours is from +y towards +x
        frames.append([(float(x), float(y), float(w), float(length), float(np.pi / 2 - yaw), "car")
                       for x, y, yaw, length, w in near])
    return np.asarray(occupancy_from_boxes(frames, valid_frames=[True] * DRIVING_HORIZON), dtype=np.uint8)
