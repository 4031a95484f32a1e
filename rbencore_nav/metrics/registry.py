"""The ``--metric`` registry: one entry per named convention (``uniad``, ``stp3``, ``navitrace``, ...).

Entries are registered by the modules that implement them (:mod:`rbencore_nav.metrics.planning.conventions` for
the planning presets, :mod:`rbencore_nav.metrics.navitrace.scoring` for the NaviTrace presets); the first lookup
imports them (:data:`BUILTIN_MODULES`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from rbencore_nav.core.registry import Registry

KINDS = ("planning", "navitrace")
BUILTIN_MODULES = ("rbencore_nav.metrics.planning.conventions", "rbencore_nav.metrics.navitrace.scoring")


@dataclass(frozen=True)
class MetricSpec:
    """A registered metric convention.

    Attributes:
        name: Registry name used by ``--metric``.
        kind: ``"planning"`` or ``"navitrace"`` (decides which inputs the evaluator loads).
        preset: Frozen dataclass holding every parameter of the convention (has ``to_dict()``).
        description: One line for ``list-metrics``.
        version: Metric-definition version; bump when numbers could change.
    """

    name: str
    kind: str
    preset: Any
    description: str
    version: str = "1"

    def to_dict(self) -> dict[str, Any]:
        """Name, kind, version, description and the preset's parameters (echoed by every result)."""
        return {"name": self.name, "kind": self.kind, "version": self.version, "description": self.description,
                "parameters": self.preset.to_dict()}


METRICS: Registry[MetricSpec] = Registry("metric")


def register_metric(spec: MetricSpec) -> MetricSpec:
    """Register ``spec``; duplicates are refused."""
    if spec.kind not in KINDS:
        raise ValueError(f"metric {spec.name!r}: kind must be one of {KINDS}")
    return METRICS.register(spec.name, spec)


def load_builtin_metrics() -> None:
    """Import the modules that register the built-in presets (idempotent)."""
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)


def get_metric(name: str) -> MetricSpec:
    """Look up a metric by name (``KeyError`` lists the valid names)."""
    load_builtin_metrics()
    return METRICS.get(name)


def list_metrics() -> list[MetricSpec]:
    """All registered metrics in registration order."""
    load_builtin_metrics()
    return [METRICS.get(n) for n in METRICS.names()]
