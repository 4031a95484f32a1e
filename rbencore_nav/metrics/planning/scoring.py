"""Exact UniAD / ST-P3 open-loop planning metrics (L2 and GT-masked box collision), vectorised over samples.

Frame and layout (one convention everywhere, inputs are never modified):

* Trajectories are cumulative future waypoints at 0.5 s (steps 1..6, the current pose excluded), in metres, in
  the current LiDAR frame used by GPT-Driver / Agent-Driver: **x right, y forward**, origin at the LiDAR.
* Occupancy is ``(N, 6, 200, 200)`` integer, one frame per future step, indexed ``[row, col]`` with
  **row = y index, col = x index**: cell ``(i, j)`` covers ``y in [-50 + 0.5 i, -50 + 0.5 (i + 1))`` and
  ``x in [-50 + 0.5 j, -50 + 0.5 (j + 1))``. Row 0 is the *rearmost* row (y = -50 m), so an ``imshow`` needs
  ``origin="lower"`` to look like a map. 0 = free, non-zero = occupied, 255 = frame past the scene end. This is
  the layout of Agent-Driver's ``uniad_gt_seg.pkl`` as its evaluator feeds it to the UniAD metric (net effect
  of the reference's two x negations: raw x against the unflipped grid).

Rules (``docs/metrics.md``, "Open-loop planning"):

* L2 at step t: ``sqrt(sum_xy (pred - gt)^2 * mask)``; a masked step adds 0 but its sample stays counted.
* Ego footprint: the 1.85 m x 4.084 m box, centre 0.5 m ahead of the waypoint, never rotated, filled once with
  ``skimage.draw.polygon`` on ``(corner - bx) / dx`` (32 cells, rows 97-104 x cols 98-101 at the origin). At
  step t each cell moves to ``row = int32(y/dx + r)``, ``col = int32(x/dx + c)`` (truncation), clipped to
  [0, 199]; the step hits if any covered cell is non-zero.
* Box collision at t counts only where the GT trajectory's own footprint does not hit (so 255 frames never
  count but stay in the denominator). The point variant (``obj_col``, not reported) adds the occupancy *value*
  of the cell ``trunc((c + 49.75) / 0.5)`` of the predicted point, skipped outside [0, 200), same GT mask.
* ``n_gt_collision`` (Agent-Driver): samples whose GT footprint hits at a step whose frame has a free (0) cell.

Examples:
    >>> res = evaluate_planning(pred, gt, gt_mask, occupancy, convention="uniad")  # doctest: +SKIP
    >>> res.l2["avg"], res.collision["3s"]  # doctest: +SKIP
"""

from __future__ import annotations

import logging
from array import array
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from rbencore_nav.metrics.planning.conventions import PRESETS, PlanningPreset, get_planning_preset
from rbencore_nav.metrics.registry import MetricFamily, MetricSpec, Quantity, register_metric

logger = logging.getLogger(__name__)

METRIC_VERSION = "1"

ACCUMULATION_NOTE = (
    "Per-sample values are float64 (L2 bit-identical to the reference). Aggregates reproduce the reference "
    "float32 state: L2 is accumulated sample by sample as float32(float64(state) + l2), collision counts are "
    "exact integers, per-step values are float32(sum) / float32(N), and the reported columns and Avg follow "
    "Agent-Driver evaluation.py's float32 operation order (bit-identical for 'uniad'). 'stp3' mean-up-to-t "
    "columns are the correctly rounded float32 mean of the float32 per-step values; torch's float32 mean may "
    "differ by up to 3 ulp (~4e-7 relative). The *_float64 fields hold the same quantities in float64."
)


@lru_cache(maxsize=16)
def _footprint_cells(width: float, length: float, offset: float, bx: float, dx: float) -> np.ndarray:
    from skimage.draw import polygon

    fwd = np.array([-length / 2.0 + offset, length / 2.0 + offset, length / 2.0 + offset, -length / 2.0 + offset])
    lat = np.array([width / 2.0, width / 2.0, -width / 2.0, -width / 2.0])
    rr, cc = polygon((fwd - bx) / dx, (lat - bx) / dx)
    cells = np.stack([rr, cc], axis=-1).astype(np.int64)
    cells.setflags(write=False)
    return cells


def ego_footprint_cells(convention: str | PlanningPreset = "uniad") -> np.ndarray:
    """Grid cells of the ego box for a waypoint at the origin.

    Returns:
        Read-only ``(K, 2)`` int64 array of ``[row (y index), col (x index)]``; K = 32 for ``uniad``.
    """
    p = get_planning_preset(convention)
    return _footprint_cells(p.ego_width, p.ego_length, p.ego_forward_offset, p.first_cell_centre,
                            p.grid_resolution)


@dataclass(frozen=True, eq=False)
class PlanningPerSample:
    """Per-sample, per-step planning quantities (N samples, T steps).

    Attributes:
        l2: ``(N, T)`` float64 masked L2 (m).
        collision: ``(N, T)`` bool, predicted footprint hits and the GT footprint does not (the counted event).
        gt_collision: ``(N, T)`` bool, GT footprint hits (these steps never count).
        point_collision: ``(N, T)`` int64 occupancy value under the predicted centre point (0 when GT-masked
            or outside the grid).
        pred_hit: ``(N, T)`` bool, predicted footprint hits, before GT masking.
        masked: ``(N, T)`` bool, some coordinate of the GT mask is 0.
    """

    l2: np.ndarray
    collision: np.ndarray
    gt_collision: np.ndarray
    point_collision: np.ndarray
    pred_hit: np.ndarray
    masked: np.ndarray

    _FIELDS = ("l2", "collision", "gt_collision", "point_collision", "pred_hit", "masked")
    _DTYPES = (np.float64, np.bool_, np.bool_, np.int64, np.bool_, np.bool_)

    def to_dict(self) -> dict[str, Any]:
        """Nested lists, one row per sample."""
        return {name: getattr(self, name).tolist() for name in self._FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlanningPerSample:
        """Inverse of :meth:`to_dict`."""
        return cls(**{n: np.asarray(data[n], dtype=d) for n, d in zip(cls._FIELDS, cls._DTYPES, strict=True)})


@dataclass(frozen=True, eq=False)
class PlanningResult:
    """Aggregated open-loop planning metrics for one convention.

    Attributes:
        convention: Preset name.
        preset: The preset (all parameters; echoed by :meth:`to_dict`).
        l2: Reported L2 (m) keyed by ``preset.reported_labels`` + ``"avg"``; float32-reproduced values.
        collision: Reported box-collision rate in **percent**, same keys; float32-reproduced.
        l2_float64: Same as ``l2`` computed in float64.
        collision_float64: Same as ``collision`` computed in float64 (percent).
        l2_per_step: ``(T,)`` float32 mean L2 per 0.5 s step (reference float32 accumulation).
        l2_per_step_float64: ``(T,)`` float64 mean L2 per step.
        collision_per_step: ``(T,)`` float32 GT-masked box-collision **fraction** (0..1) per step.
        collision_counts: ``(T,)`` int64 number of counted box collisions per step.
        point_collision_per_step: ``(T,)`` float32 summed centre-cell values / N per step (``obj_col``).
        n_samples: N (the denominator of every rate).
        n_gt_collision: Samples whose GT collides at a step whose frame has a free cell (Agent-Driver).
        n_masked_steps: (sample, step) pairs with a 0 in the GT mask.
        per_sample: Per-sample arrays, or None unless requested.
    """

    convention: str
    preset: PlanningPreset
    l2: dict[str, float]
    collision: dict[str, float]
    l2_float64: dict[str, float]
    collision_float64: dict[str, float]
    l2_per_step: np.ndarray
    l2_per_step_float64: np.ndarray
    collision_per_step: np.ndarray
    collision_counts: np.ndarray
    point_collision_per_step: np.ndarray
    n_samples: int
    n_gt_collision: int
    n_masked_steps: int
    per_sample: PlanningPerSample | None = None

    _ARRAYS = {"l2_per_step": np.float32, "l2_per_step_float64": np.float64, "collision_per_step": np.float32,
               "collision_counts": np.int64, "point_collision_per_step": np.float32}

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary with the preset parameters and the float32-accumulation note."""
        out: dict[str, Any] = {"metric": self.convention, "metric_version": METRIC_VERSION,
                               "convention": self.convention, "preset": self.preset.to_dict(),
                               "n_samples": self.n_samples, "n_gt_collision": self.n_gt_collision,
                               "n_masked_steps": self.n_masked_steps}
        for key in ("l2", "collision", "l2_float64", "collision_float64"):
            out[key] = dict(getattr(self, key))
        for key in self._ARRAYS:
            out[key] = getattr(self, key).tolist()
        out["units"] = {"l2": "m", "collision": "percent", "collision_per_step": "fraction",
                        "point_collision_per_step": "mean occupancy value per sample"}
        out["accumulation"] = ACCUMULATION_NOTE
        out["per_sample"] = self.per_sample.to_dict() if self.per_sample is not None else None
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlanningResult:
        """Inverse of :meth:`to_dict`."""
        kw: dict[str, Any] = {k: data[k] for k in ("convention", "n_samples", "n_gt_collision", "n_masked_steps")}
        kw["preset"] = PlanningPreset.from_dict(data["preset"])
        for key in ("l2", "collision", "l2_float64", "collision_float64"):
            kw[key] = {k: float(v) for k, v in data[key].items()}
        for key, dtype in cls._ARRAYS.items():
            kw[key] = np.asarray(data[key], dtype=dtype)
        ps = data.get("per_sample")
        kw["per_sample"] = PlanningPerSample.from_dict(ps) if ps is not None else None
        return cls(**kw)


# ----------------------------------------------------------------------------------------------- validation
def _as_trajectory(name: str, value: Any, horizon: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a float array of shape (N, {horizon}, 2), got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (N, {horizon}, 2) [samples, steps, (x, y)], got {arr.shape}"
                         + (f"; add the sample axis with {name}[None]" if arr.ndim == 2 else ""))
    _check_steps(name, arr.shape[1], horizon, f"{name}[:, 1:]")
    arr = arr.astype(np.float64, copy=False)
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{name}: non-finite values in {int(bad.sum())} sample(s), first at index "
                         f"{int(np.flatnonzero(bad)[0])}")
    return arr


def _check_steps(name: str, steps: int, horizon: int, fix: str) -> None:
    if steps == horizon + 1:
        raise ValueError(f"{name}: got {steps} steps, expected {horizon}. A leading 'current' step is never "
                         f"dropped silently; if step 0 is the current pose, pass {fix}")
    if steps != horizon:
        raise ValueError(f"{name}: expected {horizon} future steps on axis 1, got {steps}")


def _as_mask(value: Any, n: int, horizon: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"gt_mask: expected 0/1 values, got dtype {arr.dtype}")
    if arr.ndim not in (2, 3) or arr.shape[0] != n or (arr.ndim == 3 and arr.shape[2] != 2):
        raise ValueError(f"gt_mask: expected shape ({n}, {horizon}, 2) or ({n}, {horizon}), got {arr.shape}")
    _check_steps("gt_mask", arr.shape[1], horizon, "gt_mask[:, 1:]")
    arr = arr.astype(np.float64, copy=False)
    bad = ~((arr == 0) | (arr == 1)).reshape(n, -1).all(axis=1)
    if bad.any():
        raise ValueError(f"gt_mask: values must be 0 or 1; {int(bad.sum())} sample(s) violate this, first at "
                         f"index {int(np.flatnonzero(bad)[0])}")
    return np.broadcast_to(arr[..., None], (n, horizon, 2)) if arr.ndim == 2 else arr


def _as_occupancy(value: Any, n: int, preset: PlanningPreset) -> np.ndarray:
    arr = np.asarray(value)
    size, horizon = preset.grid_size, preset.horizon
    want = f"({n}, {horizon}, {size}, {size})"
    if arr.dtype.kind not in "biu":
        raise TypeError(f"occupancy: expected an integer (uint8) array {want}, got dtype {arr.dtype}; "
                        f"cast with .astype(np.uint8)")
    if arr.ndim != 4 or arr.shape[0] != n or arr.shape[2:] != (size, size):
        raise ValueError(f"occupancy: expected shape {want} [samples, steps, row=y, col=x], got {arr.shape}")
    _check_steps("occupancy", arr.shape[1], horizon, "occupancy[:, 1:]")
    return arr


def validate_inputs(pred: Any, gt: Any, gt_mask: Any, occupancy: Any, convention: str | PlanningPreset = "uniad",
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check shapes/dtypes and return float64 ``pred, gt``, ``(N, T, 2)`` mask and the occupancy (no copies of it).

    Raises:
        TypeError / ValueError naming the argument, the expected and the received shape or dtype.
    """
    preset = get_planning_preset(convention)
    pred64 = _as_trajectory("pred", pred, preset.horizon)
    gt64 = _as_trajectory("gt", gt, preset.horizon)
    if gt64.shape != pred64.shape:
        raise ValueError(f"gt: shape {gt64.shape} differs from pred {pred64.shape}")
    n = pred64.shape[0]
    if n == 0:
        raise ValueError("pred: no samples (N = 0); every rate divides by N")
    return pred64, gt64, _as_mask(gt_mask, n, preset.horizon), _as_occupancy(occupancy, n, preset)


# ------------------------------------------------------------------------------------------------- kernels
@lru_cache(maxsize=16)
def _separable(cells_key: tuple[tuple[int, int], ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Row offsets (R,), column offsets (C,) and the (R, C) membership mask (None when it is a full rectangle).

    The reference maps every cell independently (``row = int32(y/dx + r)``, ``col = int32(x/dx + c)``), so a
    row depends only on its offset ``r`` and a column only on ``c``: evaluating the R + C distinct offsets and
    taking the product is bit-identical to evaluating all K cells.
    """
    cells = np.array(cells_key, dtype=np.int64)
    r_off, r_inv = np.unique(cells[:, 0], return_inverse=True)
    c_off, c_inv = np.unique(cells[:, 1], return_inverse=True)
    member = np.zeros((r_off.size, c_off.size), dtype=bool)
    member[r_inv, c_inv] = True
    return r_off, c_off, (None if member.all() else member)


def _footprint_rows_cols(traj: np.ndarray, preset: PlanningPreset
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Clipped grid rows ``(..., R)`` and columns ``(..., C)`` of the footprint, plus the membership mask."""
    cells = _footprint_cells(preset.ego_width, preset.ego_length, preset.ego_forward_offset,
                             preset.first_cell_centre, preset.grid_resolution)
    r_off, c_off, member = _separable(tuple(map(tuple, cells.tolist())))
    dx, hi = preset.grid_resolution, preset.grid_size - 1
    with np.errstate(invalid="ignore", over="ignore"):  # same int32 cast as the reference, even when huge
        rows = ((traj[..., 1] / dx)[..., None] + r_off).astype(np.int32)
        cols = ((traj[..., 0] / dx)[..., None] + c_off).astype(np.int32)
    np.clip(rows, 0, hi, out=rows)
    np.clip(cols, 0, hi, out=cols)
    return rows, cols, member


def _hits_general(occ: np.ndarray, n_idx: np.ndarray, t_idx: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                  member: np.ndarray | None) -> np.ndarray:
    """Hit flags by plain fancy indexing; index arrays broadcast to ``(..., )`` with rows ``(..., R)``."""
    vals = occ[n_idx[..., None, None], t_idx[..., None, None], rows[..., :, None], cols[..., None, :]]
    return (vals[..., member] if member is not None else vals.reshape(*vals.shape[:-2], -1)).any(axis=-1)


def _word_masks(nc: int) -> tuple[np.ndarray, np.ndarray]:
    """For a byte offset b in 0..7: masks selecting bytes b..b+nc-1 in a little-endian word and its successor."""
    full = (1 << 64) - 1
    lo = [((1 << (8 * nc)) - 1) << (8 * b) & full for b in range(8)]
    hi = [(1 << (8 * (b + nc - 8))) - 1 if b + nc > 8 else 0 for b in range(8)]
    return np.array(lo, dtype=np.uint64), np.array(hi, dtype=np.uint64)


def _word_path_ok(occ: np.ndarray, n_cols: int, member: np.ndarray | None) -> bool:
    return (member is None and occ.dtype.itemsize == 1 and occ.flags.c_contiguous and occ.shape[3] % 8 == 0
            and occ.ctypes.data % 8 == 0 and n_cols <= 8)


def _hits_words(occ: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Fast hit test: each footprint row is ``nc`` consecutive bytes, read as one or two 64-bit words.

    Exact: entries whose columns are not exactly ``c0, c0+1, ...`` (clipped at the border) use the general path.
    """
    n, t, h, w = occ.shape
    words = occ.reshape(-1).view("<u8")
    wpr, nc = w // 8, cols.shape[-1]
    c0 = cols[..., 0]
    frame = ((np.arange(n)[:, None] * t + np.arange(t)[None, :]) * (h * wpr)).reshape((n, t) + (1,) * (c0.ndim - 2))
    widx = (frame + (c0 >> 3))[..., None] + rows * wpr  # (..., R) word holding byte c0 of each footprint row
    lo_mask, hi_mask = _word_masks(nc)
    b = c0 & 7
    out = ((words.take(widx) & lo_mask[b][..., None]) != 0).any(axis=-1)
    two = np.nonzero(b > 8 - nc)  # the row's bytes straddle two words
    # mode="clip": a clipped footprint in the very last row may point one word past the end (fixed up below)
    out[two] |= ((words.take(widx[two] + 1, mode="clip") & hi_mask[b[two]][..., None]) != 0).any(axis=-1)
    bad = np.nonzero((np.diff(cols, axis=-1) != 1).any(axis=-1))
    if bad[0].size:
        out[bad] = _hits_general(occ, bad[0], bad[1], rows[bad], cols[bad], None)
    return out


def footprint_hits_unchecked(traj: np.ndarray, occ: np.ndarray, preset: PlanningPreset) -> np.ndarray:
    """Footprint hit test on validated arrays: ``traj (N, T, ..., 2)`` float64 -> ``(N, T, ...)`` bool."""
    rows, cols, member = _footprint_rows_cols(traj, preset)
    if _word_path_ok(occ, cols.shape[-1], member):
        return _hits_words(occ, rows, cols)
    n, t = occ.shape[:2]
    extra = (None,) * (traj.ndim - 3)
    n_idx = np.arange(n)[(slice(None), None, *extra)]
    t_idx = np.arange(t)[(None, slice(None), *extra)]
    return _hits_general(occ, n_idx, t_idx, rows, cols, member)


def footprint_hits(traj: Any, occupancy: Any, convention: str | PlanningPreset = "uniad") -> np.ndarray:
    """Whether the ego footprint at each waypoint covers a non-zero cell (255 counts).

    Args:
        traj: ``(N, T, 2)`` waypoints (m, x right / y forward).
        occupancy: ``(N, T, H, W)`` integer grid, ``[row = y, col = x]``.
        convention: Preset supplying the ego box and the grid.

    Returns:
        ``(N, T)`` bool.
    """
    preset = get_planning_preset(convention)
    t64 = _as_trajectory("traj", traj, preset.horizon)
    return footprint_hits_unchecked(t64, _as_occupancy(occupancy, t64.shape[0], preset), preset)


def _point_values(traj: np.ndarray, occ: np.ndarray, preset: PlanningPreset) -> np.ndarray:
    """Occupancy value under each waypoint (trunc rule), 0 where the cell is outside the grid: (N, T) int64."""
    bx, dx, size = preset.first_cell_centre, preset.grid_resolution, preset.grid_size
    fr = (traj[..., 1] - bx) / dx
    fc = (traj[..., 0] - bx) / dx
    inside = (fr > -1.0) & (fr < size) & (fc > -1.0) & (fc < size)  # trunc(v) in [0, size)
    out = np.zeros(traj.shape[:2], dtype=np.int64)
    n_idx, t_idx = np.nonzero(inside)
    out[n_idx, t_idx] = occ[n_idx, t_idx, fr[inside].astype(np.int64), fc[inside].astype(np.int64)]
    return out


def _has_free_cell(frame: np.ndarray) -> bool:
    if frame.dtype.kind == "u":
        return bool(frame.min() == 0)
    return not bool(frame.all())


def _count_gt_collision_samples(gt_hit: np.ndarray, occ: np.ndarray) -> int:
    """Samples with a GT hit at a step whose frame contains a 0 cell (Agent-Driver's ``gt_collision``)."""
    n_idx, t_idx = np.nonzero(gt_hit)
    if n_idx.size == 0:
        return 0
    h, w = occ.shape[2:]
    # Cheap pre-check on the four corner cells; only frames without a free corner are scanned fully.
    corners = np.stack([occ[n_idx, t_idx, r, c] for r, c in ((0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1))],
                       axis=1)
    free = (corners == 0).any(axis=1)
    counted = set(n_idx[free].tolist())
    n_c, t_c = n_idx[~free], t_idx[~free]  # grouped by sample (np.nonzero is in C order)
    if n_c.size == 0:
        return len(counted)
    bounds = np.flatnonzero(np.r_[True, n_c[1:] != n_c[:-1], True])
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        n = int(n_c[a])
        if n in counted:
            continue
        steps = t_c[a:b]  # one scan over all remaining hit frames of the sample (a slice when contiguous)
        block = occ[n, steps[0]:steps[-1] + 1] if steps[-1] - steps[0] == b - a - 1 else occ[n, steps]
        if _has_free_cell(block):
            counted.add(n)
    return len(counted)


def compute_per_sample(pred: Any, gt: Any, gt_mask: Any, occupancy: Any,
                       convention: str | PlanningPreset = "uniad") -> tuple[PlanningPerSample, int]:
    """Per-sample arrays and the Agent-Driver ``n_gt_collision`` count (see :func:`evaluate_planning`)."""
    preset = get_planning_preset(convention)
    pred64, gt64, mask, occ = validate_inputs(pred, gt, gt_mask, occupancy, preset)
    sq = (pred64 - gt64) ** 2 * mask
    l2 = np.sqrt(sq[..., 0] + sq[..., 1])
    # GT and prediction in one gather: their footprints share cache lines of the same frame.
    hits = footprint_hits_unchecked(np.stack([gt64, pred64], axis=2), occ, preset)
    gt_hit, pred_hit = hits[..., 0], hits[..., 1]
    points = np.where(gt_hit, 0, _point_values(pred64, occ, preset))
    per = PlanningPerSample(l2=l2, collision=pred_hit & ~gt_hit, gt_collision=gt_hit, point_collision=points,
                            pred_hit=pred_hit, masked=(mask == 0).any(axis=-1))
    return per, _count_gt_collision_samples(gt_hit, occ)


# --------------------------------------------------------------------------------------------- aggregation
def _f32_running_sum(values: np.ndarray) -> np.ndarray:
    """Column sums of ``(N, T)`` float64 accumulated in order like the reference float32 state.

    Each step is ``state = float32(float64(state) + v)`` (``array('f')`` stores round to nearest), which is what
    ``torch_f32_state += f64_value`` does; plain numpy float32 sums would round ``v`` first.
    """
    out = np.empty(values.shape[1], dtype=np.float32)
    acc = array("f", [0.0])
    for t in range(values.shape[1]):
        acc[0] = 0.0
        for v in values[:, t].tolist():
            acc[0] = acc[0] + v
        out[t] = acc[0]
    return out


def _reduce_steps(per_step: np.ndarray, preset: PlanningPreset, dtype: type) -> list[Any]:
    """Reported columns from a per-step vector: value at s, or the mean of steps 0..s."""
    if preset.averaging == "at":
        return [dtype(per_step[s]) for s in preset.reported_steps]
    # float32 path: correctly rounded mean of the float32 values (torch's f32 mean differs by <= 3 ulp)
    return [dtype(np.mean(np.asarray(per_step[: s + 1], dtype=np.float64))) for s in preset.reported_steps]


def _any_upto(collision: np.ndarray, preset: PlanningPreset) -> np.ndarray:
    """Counts of samples with any counted collision in steps 0..s, one per reported step."""
    running = np.logical_or.accumulate(collision, axis=1)
    return np.array([int(running[:, s].sum()) for s in preset.reported_steps], dtype=np.int64)


def _table(l2_cols: list[Any], col_cols: list[Any], labels: tuple[str, ...], at_rule: bool,
           dtype: type) -> tuple[dict[str, float], dict[str, float]]:
    """L2 (m) and collision (%) dicts with Avg, in Agent-Driver ``evaluation.py`` operation order in ``dtype``."""
    k = len(l2_cols)
    l2_sum, col_sum = dtype(0.0), dtype(0.0)
    for a, b in zip(l2_cols, col_cols, strict=True):
        l2_sum, col_sum = dtype(l2_sum + a), dtype(col_sum + b)
    l2 = {lab: float(v) for lab, v in zip(labels, l2_cols, strict=True)}
    l2["avg"] = float(dtype(l2_sum / k))
    col = {lab: float(dtype(v * 100)) for lab, v in zip(labels, col_cols, strict=True)}
    col["avg"] = float(dtype(dtype(100 * col_sum) / k) if at_rule else dtype(dtype(col_sum / k) * 100))
    return l2, col


def summarise(per: PlanningPerSample, n_gt_collision: int, convention: str | PlanningPreset = "uniad",
              keep_per_sample: bool = False) -> PlanningResult:
    """Aggregate per-sample arrays into a :class:`PlanningResult` (see :data:`ACCUMULATION_NOTE`)."""
    preset = get_planning_preset(convention)
    n = per.l2.shape[0]
    counts = per.collision.sum(axis=0).astype(np.int64)
    n32 = np.float32(n)
    l2_step32 = _f32_running_sum(per.l2) / n32
    col_step32 = counts.astype(np.float32) / n32
    point32 = per.point_collision.sum(axis=0).astype(np.float32) / n32
    l2_step64 = per.l2.mean(axis=0)
    col_step64 = counts / n
    tables = {}
    for dtype, l2s, cols in ((np.float32, l2_step32, col_step32), (np.float64, l2_step64, col_step64)):
        l2_cols = _reduce_steps(l2s, preset, dtype)
        if preset.averaging == "any_upto":
            col_cols = [dtype(dtype(c) / dtype(n)) for c in _any_upto(per.collision, preset)]
        else:
            col_cols = _reduce_steps(cols, preset, dtype)
        tables[dtype] = _table(l2_cols, col_cols, preset.reported_labels, preset.averaging == "at", dtype)
    return PlanningResult(
        convention=preset.name, preset=preset, l2=tables[np.float32][0], collision=tables[np.float32][1],
        l2_float64=tables[np.float64][0], collision_float64=tables[np.float64][1], l2_per_step=l2_step32,
        l2_per_step_float64=l2_step64, collision_per_step=col_step32, collision_counts=counts,
        point_collision_per_step=point32, n_samples=n, n_gt_collision=int(n_gt_collision),
        n_masked_steps=int(per.masked.sum()), per_sample=per if keep_per_sample else None)


def evaluate_planning(pred: Any, gt: Any, gt_mask: Any, occupancy: Any, convention: str | PlanningPreset = "uniad",
                      per_sample: bool = False) -> PlanningResult:
    """UniAD / ST-P3 open-loop L2 and collision metrics, exactly as the reference computes them.

    Args:
        pred: ``(N, 6, 2)`` planned waypoints (m), steps 0.5 ... 3.0 s, x right / y forward, current LiDAR
            frame. A 7th leading "current" step is an error (slice it off yourself).
        gt: ``(N, 6, 2)`` GT future ego positions, same frame (zero-filled past the scene end).
        gt_mask: ``(N, 6, 2)`` or ``(N, 6)`` of 0/1; 0 past the scene end. Both forms are equivalent.
        occupancy: ``(N, 6, 200, 200)`` uint8 (any integer/bool dtype accepted), ``[row = y index,
            col = x index]``, 0 free, non-zero occupied, 255 beyond the scene end (module docstring).
        convention: Registered preset name (``"uniad"``: value at steps 1, 3, 5; ``"stp3"``: mean of steps
            0..1, 0..3, 0..5; ``"any_within_horizon"``) or a :class:`PlanningPreset`. Avg is the mean of the
            three reported numbers.
        per_sample: Keep the per-sample arrays in ``result.per_sample``.

    Returns:
        :class:`PlanningResult`; ``collision`` in percent, ``collision_per_step`` as a fraction. Inputs are
        never modified.

    Raises:
        TypeError / ValueError: wrong shape, dtype, step count, mask values or non-finite waypoints.
    """
    preset = get_planning_preset(convention)
    per, n_gt = compute_per_sample(pred, gt, gt_mask, occupancy, preset)
    result = summarise(per, n_gt, preset, keep_per_sample=per_sample)
    logger.debug("planning %s: N=%d gt_collision=%d masked_steps=%d", preset.name, result.n_samples,
                 result.n_gt_collision, result.n_masked_steps)
    return result


# ----------------------------------------------------------------------------------------------- registry

_UNITS = (("l2", "m"), ("collision", "percent"))


def planning_quantities(result: PlanningResult | None, preset: PlanningPreset) -> list[Quantity]:
    """The reported numbers of a planning result: ``l2`` (m) and ``collision`` (percent) per reported horizon
    and ``avg`` (values None when nothing was scored)."""
    out = []
    for quantity, unit in _UNITS:
        values = None if result is None else getattr(result, quantity)
        for label in (*preset.reported_labels, "avg"):
            v = None if values is None else values.get(label)
            out.append(Quantity(quantity, label, None if v is None else float(v), unit))
    return out


PLANNING = MetricFamily("planning", domain="driving", result_type=PlanningResult, quantities=planning_quantities,
                        headline=("collision", "avg"))

for _preset in PRESETS:
    register_metric(MetricSpec(_preset.name, PLANNING, _preset, _preset.description))
