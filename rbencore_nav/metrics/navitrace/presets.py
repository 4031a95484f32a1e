"""NaviTrace presets and the per-embodiment penalty table (class values).

:mod:`rbencore_nav.metrics.navitrace.scoring` registers the two presets in
:data:`rbencore_nav.metrics.registry.METRICS`. What each preset reproduces or fixes, and the penalty table:
``docs/metrics.md``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from rbencore_nav.metrics.registry import preset_of

REFERENCE_COMMIT = "2a7bfcb"
BAD_SCORE_THRESHOLD = 3234.75  # mean raw cost of the reference's "Straight Forward" baseline
DISTANCE_THRESHOLD_PX = 35.0  # tolerance band around the GT raster; strictly greater is penalised
PENALTY_SCALE = 0.8  # the reference's "Adjust scale" factor on the TSV values (not in the paper)
NUM_LABELS = 65  # Mapillary-Vistas ids 0..64; 65 is the ignore value (mask value 0)
_DATA_FILE = "penalties.json"


# ----------------------------------------------------------------------------------------------- presets


@dataclass(frozen=True)
class NaviTracePreset:
    """Every parameter of one NaviTrace convention.

    Attributes:
        name: Registry name (``navitrace`` / ``navitrace-strict``).
        reproduce_quirks: True reproduces the reference's Q1-Q3 and degenerate-case behaviour exactly.
        strict_parse: True accepts only a bracketed list of pairs (no number-pairing fallback).
        bad_score_threshold: Raw cost mapped to score 0 (3234.75).
        distance_threshold_px: Band half-width in pixels; penalised where the distance is strictly greater.
        penalty_scale: Factor on the TSV class values (0.8).
        reference_commit: EVAL commit the preset is pinned to.
        invalid_score: Score given to invalid rows for the penalised mean (None: drop them); strict only.
    """

    name: str
    reproduce_quirks: bool
    strict_parse: bool
    bad_score_threshold: float = BAD_SCORE_THRESHOLD
    distance_threshold_px: float = DISTANCE_THRESHOLD_PX
    penalty_scale: float = PENALTY_SCALE
    reference_commit: str = REFERENCE_COMMIT
    invalid_score: float | None = None

    def __post_init__(self) -> None:
        if self.reproduce_quirks and self.invalid_score is not None:
            raise ValueError(f"preset {self.name!r}: invalid_score needs reproduce_quirks=False (the reference "
                             "drops invalid rows)")

    def to_dict(self) -> dict[str, Any]:
        """Every parameter, JSON-serialisable."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NaviTracePreset:
        """Inverse of :meth:`to_dict`."""
        return cls(**d)


NAVITRACE = NaviTracePreset("navitrace", reproduce_quirks=True, strict_parse=False)
NAVITRACE_STRICT = NaviTracePreset("navitrace-strict", reproduce_quirks=False, strict_parse=True)

def get_preset(preset: str | NaviTracePreset) -> NaviTracePreset:
    """Resolve a preset name (or pass a preset through); unknown names raise ``KeyError`` listing the valid ones."""
    return preset_of(preset, NaviTracePreset)


# ------------------------------------------------------------------------------------------ class values


@lru_cache(maxsize=1)
def _penalty_table() -> dict[str, Any]:
    text = resources.files("rbencore_nav.metrics.navitrace").joinpath(_DATA_FILE).read_text(encoding="utf-8")
    table = json.loads(text)
    ids = [c["id"] for c in table["classes"]]
    if ids != list(range(NUM_LABELS)):
        raise ValueError(f"{_DATA_FILE}: class ids must be 0..{NUM_LABELS - 1} in order")
    return table


EMBODIMENTS: tuple[str, ...] = tuple(_penalty_table()["embodiments"])


def check_embodiment(embodiment: str) -> str:
    """Return ``embodiment`` if it is one of :data:`EMBODIMENTS` (exact spelling), else raise ``ValueError``."""
    if embodiment not in EMBODIMENTS:
        raise ValueError(f"unknown embodiment {embodiment!r}; valid: {', '.join(EMBODIMENTS)}")
    return embodiment


@lru_cache(maxsize=16)
def _class_values(embodiment: str, scale: float) -> np.ndarray:
    # float(raw) * 0.8 in the same order of operations as the reference, so values are bit-identical.
    vals = np.array([float(c["raw"][embodiment]) * scale for c in _penalty_table()["classes"]])
    vals.setflags(write=False)
    return vals


def class_values(embodiment: str, scale: float = PENALTY_SCALE) -> np.ndarray:
    """Per-label mask values ``(65,)`` float64 for ``embodiment``: ``scale * TSV[name(id)][embodiment]``."""
    return _class_values(check_embodiment(embodiment), float(scale))


def label_values(labels: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Map label ids to class values; ids outside 0..64 (e.g. the ignore value 65) give 0."""
    out = np.zeros(labels.shape, dtype=np.float64)
    ok = (labels >= 0) & (labels < NUM_LABELS)
    out[ok] = values[labels[ok]]
    return out

