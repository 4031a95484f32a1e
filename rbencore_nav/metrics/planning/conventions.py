"""Named open-loop planning conventions (``uniad``, ``stp3``, ``any_within_horizon``).

Each convention is a frozen :class:`PlanningPreset`, registered in :data:`rbencore_nav.metrics.registry.METRICS`
with the planning family by :mod:`rbencore_nav.metrics.planning.scoring`. The per-step quantities (L2 at step t, GT-masked box collision at step t) are identical for all
presets; the presets differ in how the six 0.5 s steps are reduced to the reported 1 s / 2 s / 3 s columns and in
which object classes the GT occupancy should contain (``docs/metrics.md``, "UniAD vs ST-P3").

Examples:
    >>> from rbencore_nav.metrics.planning.conventions import get_planning_preset
    >>> get_planning_preset("uniad").reported_labels
    ('1s', '2s', '3s')
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from rbencore_nav.core.records import DRIVING_DT, DRIVING_HORIZON
from rbencore_nav.metrics.registry import preset_of

#: nuScenes detection classes counted as vehicles by UniAD's ``GenerateOccFlowLabels(only_vehicle=True)``.
VEHICLE_CLASSES: tuple[str, ...] = ("car", "bus", "construction_vehicle", "bicycle", "motorcycle", "truck",
                                    "trailer")
#: ST-P3 planning occupancy: vehicles and pedestrians.
VEHICLE_AND_PEDESTRIAN_CLASSES: tuple[str, ...] = VEHICLE_CLASSES + ("pedestrian",)

#: Reduction rules from the per-step vector ``v[0..T-1]`` to one reported value per reported step ``s``.
AVERAGING_RULES: dict[str, str] = {
    "at": "value at step s (UniAD): v[s]",
    "mean_upto": "mean of steps 0..s (ST-P3 'average of averages'): mean(v[0:s+1])",
    "any_upto": "L2: mean of steps 0..s; collision: fraction of samples with any counted collision in 0..s "
                "(BEV-Planner-style max over steps)",
}

_UNIAD_COMMITS = (("OpenDriveLab/UniAD", "dd161b22"), ("USC-GVL/Agent-Driver", "3ea566e9"))
_STP3_COMMITS = (("OpenDriveLab/ST-P3", "6b11e132"), ("OpenDriveLab/UniAD", "dd161b22"),
                 ("USC-GVL/Agent-Driver", "3ea566e9"))


@dataclass(frozen=True)
class PlanningPreset:
    """Every parameter of one open-loop planning convention.

    Attributes:
        name: Registry name.
        description: One line for ``list-metrics``.
        horizon: Number of future waypoints (steps), excluding the current pose.
        dt: Seconds between waypoints.
        reported_steps: 0-based step indices reported as columns (1, 3, 5 -> 1 s, 2 s, 3 s).
        averaging: One of :data:`AVERAGING_RULES`.
        ego_width: Ego box lateral size (m, along x).
        ego_length: Ego box longitudinal size (m, along y).
        ego_forward_offset: Box centre ahead of the waypoint (m, along +y); the box is never rotated.
        grid_lower: Lower BEV bound for x and y (m, current LiDAR frame).
        grid_upper: Upper BEV bound for x and y (m).
        grid_resolution: Cell size (m).
        grid_size: Cells per side; must equal ``(grid_upper - grid_lower) / grid_resolution``.
        ignore_value: Occupancy value of frames past the scene end.
        occupancy_classes: Short nuScenes detection class names the GT occupancy should contain.
        gt_mask_rule: How missing future steps and GT collisions are treated (documentation).
        token_set: Which samples the convention is defined on (documentation).
        reference_commits: ``(repo, commit)`` pairs the definition was checked against.
    """

    name: str
    description: str
    horizon: int = DRIVING_HORIZON
    dt: float = DRIVING_DT
    reported_steps: tuple[int, ...] = (1, 3, 5)
    averaging: str = "at"
    ego_width: float = 1.85
    ego_length: float = 4.084
    ego_forward_offset: float = 0.5
    grid_lower: float = -50.0
    grid_upper: float = 50.0
    grid_resolution: float = 0.5
    grid_size: int = 200
    ignore_value: int = 255
    occupancy_classes: tuple[str, ...] = VEHICLE_CLASSES
    gt_mask_rule: str = ("L2 masked per coordinate (masked step adds 0, sample stays in the denominator); "
                         "steps whose GT footprint hits a non-zero cell (incl. 255 frames) never count")
    token_set: str = "all 6,019 nuScenes val keyframes"
    reference_commits: tuple[tuple[str, str], ...] = _UNIAD_COMMITS

    def __post_init__(self) -> None:
        if self.averaging not in AVERAGING_RULES:
            raise ValueError(f"preset {self.name!r}: averaging must be one of {sorted(AVERAGING_RULES)}, "
                             f"got {self.averaging!r}")
        if not self.reported_steps or any(not 0 <= s < self.horizon for s in self.reported_steps):
            raise ValueError(f"preset {self.name!r}: reported_steps {self.reported_steps} must lie in "
                             f"[0, {self.horizon})")
        span = (self.grid_upper - self.grid_lower) / self.grid_resolution
        if abs(span - self.grid_size) > 1e-9:
            raise ValueError(f"preset {self.name!r}: grid_size {self.grid_size} != (upper - lower) / res = {span}")

    @property
    def first_cell_centre(self) -> float:
        """Coordinate (m) of the centre of cell 0, ``bx`` in the reference (-49.75 m)."""
        return self.grid_lower + self.grid_resolution / 2.0

    @property
    def reported_labels(self) -> tuple[str, ...]:
        """Column labels such as ``("1s", "2s", "3s")``."""
        return tuple(f"{(s + 1) * self.dt:g}s" for s in self.reported_steps)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable parameters (tuples become lists)."""
        out = asdict(self)
        out["reported_steps"] = list(self.reported_steps)
        out["occupancy_classes"] = list(self.occupancy_classes)
        out["reference_commits"] = [list(p) for p in self.reference_commits]
        out["averaging_rule"] = AVERAGING_RULES[self.averaging]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlanningPreset:
        """Inverse of :meth:`to_dict` (derived keys such as ``averaging_rule`` are ignored)."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names - {"averaging_rule"}
        if unknown:
            raise ValueError(f"PlanningPreset.from_dict: unknown fields {sorted(unknown)}")
        kw = {k: v for k, v in data.items() if k in names}
        for key in ("reported_steps", "occupancy_classes"):
            if key in kw:
                kw[key] = tuple(kw[key])
        if "reference_commits" in kw:
            kw["reference_commits"] = tuple(tuple(p) for p in kw["reference_commits"])
        return cls(**kw)


UNIAD = PlanningPreset(
    name="uniad",
    description="UniAD open-loop planning: L2 and GT-masked box collision AT 1/2/3 s, vehicle-only occupancy",
)

STP3 = PlanningPreset(
    name="stp3",
    description="ST-P3 open-loop planning: mean of the per-step L2 / collision rates UP TO 1/2/3 s, "
                "vehicles + pedestrians occupancy",
    averaging="mean_upto",
    occupancy_classes=VEHICLE_AND_PEDESTRIAN_CLASSES,
    token_set="ST-P3 filtered val (4,819 tokens) or, as a documented variant, all 6,019 val keyframes",
    reference_commits=_STP3_COMMITS,
)

ANY_WITHIN_HORIZON = PlanningPreset(
    name="any_within_horizon",
    description="BEV-Planner-style aggregation only: collision = any GT-masked box collision within 0..t; "
                "L2 = mean up to t (UniAD grid and unrotated ego box, NOT BEV-Planner's 0.1 m grid)",
    averaging="any_upto",
    reference_commits=(("NVlabs/BEV-Planner", "01c28d6d"),),
)

PRESETS: tuple[PlanningPreset, ...] = (UNIAD, STP3, ANY_WITHIN_HORIZON)

def get_planning_preset(name: str | PlanningPreset) -> PlanningPreset:
    """Return the planning preset registered as ``name`` (a preset instance is returned unchanged).

    Raises:
        KeyError: Unknown name (the message lists the valid names).
        ValueError: ``name`` is registered but is not a planning metric.
    """
    return preset_of(name, PlanningPreset)
