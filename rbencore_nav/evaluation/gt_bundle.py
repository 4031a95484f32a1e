"""Planning ground truth: the :class:`PlanningGT` record and our GT bundle folder (write and read).

A bundle folder holds ``planning_gt.npz`` (arrays ``tokens``, ``traj``, ``mask``, ``occ`` and optionally
``occ_stp3``, shapes in :class:`PlanningGT`) and ``bundle.json`` (format, version, frame, counts, free-form meta).
Frame (:data:`FRAME`): the current keyframe's LIDAR_TOP frame in metres, x right, y forward; occupancy
``[step, row = y index, col = x index]`` on the preset grid. Conventions: ``docs/metrics.md``.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.numbers import PLANNING_LIMIT_M, out_of_range
from rbencore_nav.core.provenance import atomic_write, atomic_write_json
from rbencore_nav.core.strict_json import load_json
from rbencore_nav.metrics.planning.conventions import UNIAD

BUNDLE_FORMAT = "rbencore-planning-gt"
BUNDLE_VERSION = 1
BUNDLE_NPZ = "planning_gt.npz"
BUNDLE_JSON = "bundle.json"
FRAME = "LIDAR_TOP of the current keyframe; metres; x right, y forward; occ[step, row=y, col=x], 0.5 m cells"
HORIZON = UNIAD.horizon  # the bundle holds the planning presets' steps and grid
GRID = UNIAD.grid_size


@dataclass(frozen=True)
class PlanningGT:
    """Planning ground truth for N tokens, in the metric frame (module docstring).

    Attributes:
        tokens: N unique sample tokens.
        traj: (N, 6, 2) float64 future ego positions in metres (steps 0.5 .. 3.0 s).
        mask: (N, 6, 2) uint8, 1 where the future keyframe exists.
        occ: (N, 6, 200, 200) uint8 vehicle-only occupancy (``uniad``); 255 past the scene end.
        occ_stp3: (N, 6, 200, 200) uint8 vehicles + pedestrians (``stp3``), or None.
        source: ``"bundle"``, ``"agent-driver"`` or ``"opendrivevla"``.
        path: Where it was loaded from.
        notes: Human-readable record of every quirk applied while loading (e.g. dropped current steps).
    """

    tokens: tuple[str, ...]
    traj: np.ndarray
    mask: np.ndarray
    occ: np.ndarray
    occ_stp3: np.ndarray | None = None
    source: str = "bundle"
    path: str = ""
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _check_gt_arrays(self.path or "<memory>", self.tokens, self.traj, self.mask, self.occ, self.occ_stp3)

    def __len__(self) -> int:
        return len(self.tokens)

    def subset(self, tokens: Sequence[str]) -> PlanningGT:
        """The GT of ``tokens`` only, in that order (``ValueError`` naming the absent ones)."""
        where = {t: i for i, t in enumerate(self.tokens)}
        absent = [t for t in tokens if t not in where]
        if absent:
            raise ValueError(f"{self.path or 'GT'}: {len(absent)} tokens are not in the GT, e.g. {absent[:3]}")
        idx = np.array([where[t] for t in tokens], dtype=np.int64)
        return replace(self, tokens=tuple(tokens), traj=self.traj[idx], mask=self.mask[idx], occ=self.occ[idx],
                       occ_stp3=None if self.occ_stp3 is None else self.occ_stp3[idx])

    @property
    def n_masked_steps(self) -> int:
        """Number of (token, step) pairs whose GT step is masked out (any coordinate 0)."""
        return int((self.mask == 0).any(axis=-1).sum())

    def occupancy(self, which: str) -> tuple[np.ndarray, str | None]:
        """The occupancy for a convention's class set.

        Args:
            which: ``"vehicle"`` (uniad) or ``"vehicle+pedestrian"`` (stp3).

        Returns:
            ``(occ (N,6,200,200) uint8, note)``; ``note`` is not None when the vehicle-only grid had to stand
            in for the vehicle+pedestrian one because this GT has no ``occ_stp3``.
        """
        if which == "vehicle":
            return self.occ, None
        if which == "vehicle+pedestrian":
            if self.occ_stp3 is not None:
                return self.occ_stp3, None
            return self.occ, (f"{self.path}: no vehicle+pedestrian occupancy (occ_stp3); the vehicle-only grid "
                              "was used instead, so collision is NOT the ST-P3 class set")
        raise ValueError(f"unknown occupancy class set {which!r}; valid: 'vehicle', 'vehicle+pedestrian'")

    def summary(self) -> dict[str, Any]:
        """Counts and provenance for results files."""
        return {"source": self.source, "path": self.path, "n_tokens": len(self),
                "n_masked_steps": self.n_masked_steps, "has_occ_stp3": self.occ_stp3 is not None,
                "notes": list(self.notes)}


def _check_gt_arrays(where: str, tokens: Sequence[str], traj: np.ndarray, mask: np.ndarray, occ: np.ndarray,
                     occ_stp3: np.ndarray | None) -> None:
    n = len(tokens)
    if len(set(tokens)) != n:
        dup = sorted({t for t in tokens if list(tokens).count(t) > 1})[:5]
        raise ValueError(f"{where}: duplicate tokens {dup}")
    expect = {"traj": (traj, (n, HORIZON, 2)), "mask": (mask, (n, HORIZON, 2)), "occ": (occ, (n, HORIZON, GRID, GRID))}
    if occ_stp3 is not None:
        expect["occ_stp3"] = (occ_stp3, (n, HORIZON, GRID, GRID))
    for name, (arr, shape) in expect.items():
        if not isinstance(arr, np.ndarray) or arr.shape != shape:
            got = getattr(arr, "shape", type(arr).__name__)
            raise ValueError(f"{where}: field {name!r} must have shape {shape}, got {got}")
    if traj.dtype != np.float64 or not np.isfinite(traj).all():
        raise ValueError(f"{where}: field 'traj' must be finite float64 (dtype {traj.dtype})")
    if out_of_range(traj, PLANNING_LIMIT_M):
        raise ValueError(f"{where}: field 'traj' has values beyond ±{PLANNING_LIMIT_M:g} m")
    if mask.dtype != np.uint8 or not np.isin(mask, (0, 1)).all():
        raise ValueError(f"{where}: field 'mask' must be uint8 with values 0/1")
    for name in ("occ", "occ_stp3"):
        arr = expect.get(name, (None,))[0]
        if arr is not None and arr.dtype != np.uint8:
            raise ValueError(f"{where}: field {name!r} must be uint8, got {arr.dtype}")


# --------------------------------------------------------------------------------------------- bundle


def save_planning_bundle(path: str | Path, tokens: Sequence[str], traj: np.ndarray, mask: np.ndarray,
                         occ: np.ndarray, occ_stp3: np.ndarray | None = None,
                         meta: Mapping[str, Any] | None = None) -> Path:
    """Write a planning GT bundle folder (``planning_gt.npz`` + ``bundle.json``), each file atomically.

    Args:
        path: Output folder (created).
        tokens: N unique tokens.
        traj: (N, 6, 2) float positions in metres, metric frame.
        mask: (N, 6, 2) 0/1.
        occ: (N, 6, 200, 200) uint8 vehicle-only occupancy.
        occ_stp3: Optional (N, 6, 200, 200) uint8 vehicles + pedestrians.
        meta: Free-form provenance (``source`` key is copied to the top level of ``bundle.json``).

    Returns:
        The folder path.
    """
    folder = Path(path)
    tokens = tuple(str(t) for t in tokens)
    traj = np.asarray(traj, dtype=np.float64)
    mask = np.asarray(mask).astype(np.uint8) if np.isin(np.asarray(mask), (0, 1)).all() else np.asarray(mask)
    occ = _as_uint8_grid(occ, f"{folder}: field 'occ'")
    occ_stp3 = None if occ_stp3 is None else _as_uint8_grid(occ_stp3, f"{folder}: field 'occ_stp3'")
    _check_gt_arrays(str(folder), tokens, traj, mask, occ, occ_stp3)
    arrays: dict[str, np.ndarray] = {"tokens": np.asarray(tokens, dtype=str), "traj": traj, "mask": mask, "occ": occ}
    if occ_stp3 is not None:
        arrays["occ_stp3"] = occ_stp3
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(folder / BUNDLE_NPZ, lambda tmp: np.savez_compressed(tmp, **arrays), suffix=".tmp.npz")
    meta = dict(meta or {})
    atomic_write_json(folder / BUNDLE_JSON, {
        "format": BUNDLE_FORMAT, "version": BUNDLE_VERSION, "frame": FRAME, "source": meta.get("source", "unknown"),
        "counts": {"n_tokens": len(tokens), "n_masked_steps": int((mask == 0).any(axis=-1).sum()),
                   "has_occ_stp3": occ_stp3 is not None},
        "meta": meta})
    return folder


def _as_uint8_grid(value: Any, where: str) -> np.ndarray:
    """Bool/integer occupancy with values in 0..255 as uint8 (anything else is an error naming ``where``)."""
    arr = np.asarray(value)
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype.kind not in "biu" or (arr.size and (arr.min() < 0 or arr.max() > 255)):
        raise ValueError(f"{where}: occupancy must be bool/integer in 0..255, got dtype {arr.dtype}")
    return arr.astype(np.uint8)


def _bundle_info(info_path: Path) -> None:
    """Check ``bundle.json`` (format and version) when it exists."""
    if not info_path.exists():
        return
    info = load_json(info_path)
    if not isinstance(info, dict):
        raise ValueError(f"{info_path}: expected a JSON object, got {type(info).__name__}")
    version = info.get("version")
    if info.get("format") != BUNDLE_FORMAT or isinstance(version, bool) or not isinstance(version, int) \
            or version > BUNDLE_VERSION:
        raise ValueError(f"{info_path}: field 'format'/'version' is {info.get('format')!r} v{version!r}, not "
                         f"{BUNDLE_FORMAT!r} v<={BUNDLE_VERSION}")


def _read_npz(npz_path: Path) -> dict[str, np.ndarray]:
    """Every array of the bundle npz; a corrupt or truncated file is a ``ValueError`` naming it."""
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as exc:
        raise ValueError(f"{npz_path}: not a readable planning GT npz ({type(exc).__name__}: {exc})") from None


def load_bundle(npz_path: Path) -> PlanningGT:
    """Read and check a bundle's ``planning_gt.npz`` (and its ``bundle.json`` when present)."""
    folder = npz_path.parent
    _bundle_info(folder / BUNDLE_JSON)
    arrays = _read_npz(npz_path)
    missing = [k for k in ("tokens", "traj", "mask", "occ") if k not in arrays]
    if missing:
        raise ValueError(f"{npz_path}: missing arrays {missing} (has {sorted(arrays)})")
    if arrays["tokens"].dtype.kind != "U" or arrays["tokens"].ndim != 1:
        raise ValueError(f"{npz_path}: field 'tokens' must be a 1-D string array, got dtype "
                         f"{arrays['tokens'].dtype} shape {arrays['tokens'].shape}")
    tokens = tuple(str(t) for t in arrays["tokens"].tolist())
    _check_gt_arrays(str(npz_path), tokens, arrays["traj"], arrays["mask"], arrays["occ"], arrays.get("occ_stp3"))
    return PlanningGT(tokens=tokens, traj=arrays["traj"],
                      mask=arrays["mask"], occ=arrays["occ"], occ_stp3=arrays.get("occ_stp3"), source="bundle",
                      path=str(folder))
