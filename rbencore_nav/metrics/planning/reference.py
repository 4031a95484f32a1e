"""A deliberately plain, per-sample re-derivation of the UniAD ``PlanningMetric`` (parity oracle and baseline).

Written from the definitions in ``docs/metrics.md``, not copied from the reference: one sample at a time,
one step at a time, the ego footprint re-filled with ``skimage.draw.polygon`` on every call, float32 running
state updated in place like the reference's ``torch.zeros(6)`` states. It is slow on purpose; use
:func:`rbencore_nav.metrics.planning.scoring.evaluate_planning` for real work. Same frame and grid layout as
:mod:`rbencore_nav.metrics.planning.scoring` (x right, y forward, ``occ[t, row = y, col = x]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_W, _H, _OFFSET = 1.85, 4.084, 0.5
_BX = np.array([-49.75, -49.75], dtype=np.float32)  # first cell centre (x, y), float32 like the reference
_DX = np.array([0.5, 0.5], dtype=np.float32)
_SIZE = 200


@dataclass
class ReferenceState:
    """Running state of the per-sample loop (float32 like the reference; counts are exact in float32)."""

    l2: np.ndarray
    obj_box_col: np.ndarray
    obj_col: np.ndarray
    total: int = 0
    gt_collision: int = 0


def _single_footprint_collision(traj: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Per-step footprint hit of one trajectory ``(6, 2)`` on one occupancy ``(6, 200, 200)``."""
    from skimage.draw import polygon

    corners = np.array([[-_H / 2 + _OFFSET, _W / 2], [_H / 2 + _OFFSET, _W / 2], [_H / 2 + _OFFSET, -_W / 2],
                        [-_H / 2 + _OFFSET, -_W / 2]])  # (forward, lateral)
    grid = (corners - _BX) / _DX
    rr, cc = polygon(grid[:, 0], grid[:, 1])  # row follows forward (y), column follows lateral (x)
    hit = np.zeros(traj.shape[0], dtype=bool)
    for t in range(traj.shape[0]):
        with np.errstate(invalid="ignore", over="ignore"):
            r = (traj[t, 1] / _DX[0] + rr).astype(np.int32)
            c = (traj[t, 0] / _DX[1] + cc).astype(np.int32)
        r = np.clip(r, 0, _SIZE - 1)
        c = np.clip(c, 0, _SIZE - 1)
        hit[t] = bool(np.any(seg[t, r, c]))
    return hit


def _point_value(x: float, y: float, seg_t: np.ndarray) -> int:
    """Occupancy value under a point (truncation toward zero), 0 when the cell is outside the grid."""
    row = int((y - float(_BX[1])) / float(_DX[1]))
    col = int((x - float(_BX[0])) / float(_DX[0]))
    if 0 <= row < _SIZE and 0 <= col < _SIZE:
        return int(seg_t[row, col])
    return 0


def reference_update(state: ReferenceState, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray,
                     seg: np.ndarray) -> dict[str, np.ndarray]:
    """Process ONE sample (``(6, 2)``, ``(6, 2)``, ``(6, 2)`` or ``(6,)``, ``(6, 200, 200)``) into ``state``.

    Returns:
        This sample's ``l2``, ``gt_hit``, ``box_col`` (GT-masked) and ``point_col`` arrays of shape (6,).
    """
    p = np.array(pred, dtype=np.float64)
    g = np.array(gt, dtype=np.float64)
    m = np.array(mask, dtype=np.float64)
    if m.ndim == 1:
        m = np.stack([m, m], axis=-1)
    l2 = np.sqrt(((p - g) ** 2 * m).sum(axis=-1))
    gt_hit = _single_footprint_collision(g, seg)
    box_hit = _single_footprint_collision(p, seg)
    box_col = box_hit & ~gt_hit
    point_col = np.zeros(p.shape[0], dtype=np.int64)
    for t in range(p.shape[0]):
        if not gt_hit[t]:
            point_col[t] = _point_value(p[t, 0], p[t, 1], seg[t])
    for t in np.flatnonzero(gt_hit):
        if np.any(seg[t] == 0):
            state.gt_collision += 1
            break
    np.add(state.l2, l2, out=state.l2)  # float32(float64(state) + l2), as a float32 torch state does
    np.add(state.obj_box_col, box_col.astype(np.float32), out=state.obj_box_col)
    np.add(state.obj_col, point_col.astype(np.float32), out=state.obj_col)
    state.total += 1
    return {"l2": l2, "gt_hit": gt_hit, "box_col": box_col, "point_col": point_col}


def reference_planning(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, occupancy: np.ndarray) -> dict:
    """Loop :func:`reference_update` over all samples.

    Returns:
        Dict with per-sample ``l2``, ``gt_hit``, ``box_col``, ``point_col`` of shape (N, 6), the float32
        per-step means ``L2``, ``obj_box_col``, ``obj_col`` (like the reference ``compute()``), ``total`` and
        ``gt_collision``.
    """
    state = ReferenceState(np.zeros(6, np.float32), np.zeros(6, np.float32), np.zeros(6, np.float32))
    rows = [reference_update(state, pred[i], gt[i], mask[i], occupancy[i]) for i in range(len(pred))]
    out = {k: np.stack([r[k] for r in rows]) for k in ("l2", "gt_hit", "box_col", "point_col")}
    total = np.float32(state.total)
    out.update(L2=state.l2 / total, obj_box_col=state.obj_box_col / total, obj_col=state.obj_col / total,
               total=state.total, gt_collision=state.gt_collision)
    return out


def reference_table_uniad(l2: np.ndarray, col: np.ndarray) -> tuple[list[np.float32], list[np.float32]]:
    """The ``uniad`` table row (1 s, 2 s, 3 s, Avg) in float32, L2 in m and collision in %."""
    f = np.float32
    l2_row = [l2[1], l2[3], l2[5], f(f(f(l2[1] + l2[3]) + l2[5]) / 3.0)]
    col_row = [f(col[1] * 100), f(col[3] * 100), f(col[5] * 100), f(f(100 * f(f(col[1] + col[3]) + col[5])) / 3.0)]
    return l2_row, col_row
