"""Planning GT loading: :func:`load_planning_gt` and the reference (GPT-Driver/Agent-Driver/OpenDriveVLA) pickles.

A reference folder holds ``gt_traj.pkl`` (token -> (6, 2) or (7, 2) with the current step first),
``gt_traj_mask.pkl`` (12 values, or 14 / 6 / 7), a vehicle-only segmentation pickle (``uniad_gt_seg.pkl``;
OpenDriveVLA's ``planing_gt_segmentation_val``) and optionally a vehicle + pedestrian one (``stp3_gt_seg.pkl`` /
``vad_gt_seg.pkl``). Quirks applied while loading, each recorded in :attr:`PlanningGT.notes`: a leading current
step is dropped (GT files only, never predictions), and the vehicle + pedestrian grid is flipped on the row axis
into our layout. Conventions: ``docs/metrics.md``.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.numbers import PLANNING_LIMIT_M, out_of_range, real_array
from rbencore_nav.evaluation.gt_bundle import BUNDLE_NPZ, GRID, HORIZON, PlanningGT, load_bundle

PICKLE_REFUSAL = ("{path} is a pickle; unpickling can execute arbitrary code. Pass allow_pickle=True "
                  "(CLI: --allow-pickle) only for files you trust.")
REFERENCE_FILES = {
    "traj": ("gt_traj.pkl",),
    "mask": ("gt_traj_mask.pkl",),
    "occ": ("uniad_gt_seg.pkl", "planing_gt_segmentation_val", "planing_gt_segmentation_val.pkl"),
    "occ_stp3": ("stp3_gt_seg.pkl", "vad_gt_seg.pkl"),
}


# --------------------------------------------------------------------------------------------- reference


def load_planning_gt(path: str | Path, *, allow_pickle: bool = False) -> PlanningGT:
    """Load planning GT from our bundle or a reference (GPT-Driver/Agent-Driver/OpenDriveVLA) folder.

    Args:
        path: A bundle folder, its ``planning_gt.npz``, or a reference folder holding ``gt_traj.pkl``,
            ``gt_traj_mask.pkl`` and a segmentation pickle (module docstring lists the names and quirks).
        allow_pickle: Required for reference folders, because unpickling can run code.

    Returns:
        The :class:`PlanningGT`, tokens in file order.

    Raises:
        FileNotFoundError: Nothing recognisable at ``path``.
        PermissionError: A pickle would be needed and ``allow_pickle`` is False.
        ValueError: A field has a bad shape or values (the message names the file, token and field).
    """
    p = Path(path)
    if p.is_file() and p.suffix == ".npz":
        return load_bundle(p)
    if p.is_dir() and (p / BUNDLE_NPZ).exists():
        return load_bundle(p / BUNDLE_NPZ)
    if p.is_dir() and (p / REFERENCE_FILES["traj"][0]).exists():
        return _load_reference(p, allow_pickle=allow_pickle)
    raise FileNotFoundError(f"{p}: no planning GT found (looked for {BUNDLE_NPZ}, or the reference files "
                            f"{REFERENCE_FILES['traj'][0]} + {REFERENCE_FILES['mask'][0]} + "
                            f"{' | '.join(REFERENCE_FILES['occ'])})")


def read_pickle(path: Path, allow_pickle: bool) -> Any:
    """Unpickle a reference dict; a truncated or invalid pickle is a ``ValueError`` naming the file."""
    if not allow_pickle:
        raise PermissionError(PICKLE_REFUSAL.format(path=path))
    with open(path, "rb") as fh:
        try:
            obj = pickle.load(fh)  # noqa: S301 - opt-in, documented
        except Exception as exc:  # noqa: BLE001 - unpickling garbage raises almost any type; one message for all
            raise ValueError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc}); truncated or not a "
                             "pickle file?") from None
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path}: expected a dict token -> array, got {type(obj).__name__}")
    return obj


def _find(folder: Path, names: Sequence[str], required: bool) -> Path | None:
    for name in names:
        if (folder / name).exists():
            return folder / name
    if required:
        raise FileNotFoundError(f"{folder}: none of {list(names)} found")
    return None


def _load_reference(folder: Path, *, allow_pickle: bool) -> PlanningGT:
    files = {k: _find(folder, names, required=(k != "occ_stp3")) for k, names in REFERENCE_FILES.items()}
    raw = {k: read_pickle(f, allow_pickle) for k, f in files.items() if f is not None}
    bad = [t for t in raw["traj"] if not isinstance(t, str) or not t]
    if bad:
        raise ValueError(f"{files['traj']}: keys must be non-empty token strings, got {bad[0]!r}")
    tokens = tuple(raw["traj"])
    dropped = {"traj": 0, "mask": 0, "occ": 0, "occ_stp3": 0}
    trajs, masks, occs, occs3 = [], [], [], []
    for tok in tokens:
        for name in raw:
            if tok not in raw[name]:
                raise ValueError(f"{files[name]}: token {tok!r} from {files['traj'].name} is missing")
        t, d = _ref_traj(raw["traj"][tok], f"{files['traj']}: token {tok!r}")
        trajs.append(t)
        dropped["traj"] += d
        m, d = reference_mask(raw["mask"][tok], f"{files['mask']}: token {tok!r}")
        masks.append(m)
        dropped["mask"] += d
        o, d = _ref_occ(raw["occ"][tok], f"{files['occ']}: token {tok!r}")
        occs.append(o)
        dropped["occ"] += d
        if "occ_stp3" in raw:
            o, d = _ref_occ(raw["occ_stp3"][tok], f"{files['occ_stp3']}: token {tok!r}")
            occs3.append(o[:, ::-1, :])
            dropped["occ_stp3"] += d
    notes = [f"{files[k].name}: dropped the leading current step of {n} token(s) with 7 steps "
             "(reference odd-length rule, applied to GT files only)" for k, n in dropped.items() if n]
    if files["occ_stp3"] is not None:
        notes.append(f"{files['occ_stp3'].name}: flipped on the row axis (equivalent of the reference's "
                     "two-axis flip tested against -x)")
    source = "opendrivevla" if files["occ"].name.startswith("planing") else "agent-driver"
    return PlanningGT(tokens=tokens, traj=np.stack(trajs) if trajs else np.zeros((0, HORIZON, 2)),
                      mask=np.stack(masks) if masks else np.zeros((0, HORIZON, 2), np.uint8),
                      occ=np.stack(occs) if occs else np.zeros((0, HORIZON, GRID, GRID), np.uint8),
                      occ_stp3=np.ascontiguousarray(np.stack(occs3)) if occs3 else None,
                      source=source, path=str(folder), notes=tuple(notes))


def _squeeze_lead(arr: np.ndarray, keep: int) -> np.ndarray:
    while arr.ndim > keep and arr.shape[0] == 1:
        arr = arr[0]
    return arr


def _ref_traj(value: Any, where: str) -> tuple[np.ndarray, int]:
    try:
        arr = _squeeze_lead(real_array(value), 2)
    except ValueError as exc:
        raise ValueError(f"{where}: field 'gt_traj': {exc}") from None
    dropped = int(arr.shape == (HORIZON + 1, 2))
    arr = arr[dropped:].copy()
    if arr.shape != (HORIZON, 2):
        raise ValueError(f"{where}: field 'gt_traj' must be (6, 2) or (7, 2) with the current step, "
                         f"got {np.shape(value)}")
    if not np.isfinite(arr).all() or out_of_range(arr, PLANNING_LIMIT_M):
        raise ValueError(f"{where}: field 'gt_traj' has non-finite values or values beyond "
                         f"±{PLANNING_LIMIT_M:g} m")
    return arr, dropped


def reference_mask(value: Any, where: str) -> tuple[np.ndarray, int]:
    """A reference mask entry as ``(6, 2)`` uint8, and 1 when a leading current step was dropped."""
    try:
        arr = real_array(value, allow_bool=True).reshape(-1)
    except ValueError as exc:
        raise ValueError(f"{where}: field 'gt_traj_mask': {exc}") from None
    if not np.isin(arr, (0.0, 1.0)).all():
        raise ValueError(f"{where}: field 'gt_traj_mask' must hold only 0/1")
    if arr.size == 2 * HORIZON:
        out, dropped = arr.reshape(HORIZON, 2), 0
    elif arr.size == 2 * (HORIZON + 1):
        out, dropped = arr.reshape(HORIZON + 1, 2)[1:], 1
    elif arr.size in (HORIZON, HORIZON + 1):  # one value per step: applies to x and y
        out, dropped = np.repeat(arr[-HORIZON:, None], 2, axis=1), arr.size - HORIZON
    else:
        raise ValueError(f"{where}: field 'gt_traj_mask' must hold 12 (or 14 with the current step) values, "
                         f"got shape {np.shape(value)}")
    return out.astype(np.uint8), dropped


def _ref_occ(value: Any, where: str) -> tuple[np.ndarray, int]:
    arr = _squeeze_lead(np.asarray(value), 3)
    if arr.shape not in ((HORIZON, GRID, GRID), (HORIZON + 1, GRID, GRID)):
        raise ValueError(f"{where}: occupancy must be (1, 6|7, 200, 200), got {np.shape(value)}")
    if arr.dtype != np.uint8:
        if not (np.isfinite(arr).all() and (arr == np.round(arr)).all() and arr.min() >= 0 and arr.max() <= 255):
            raise ValueError(f"{where}: occupancy values must be integers in 0..255")
        arr = arr.astype(np.uint8)
    if arr.shape[0] == HORIZON + 1:
        return arr[1:], 1
    return arr, 0
