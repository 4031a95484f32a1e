"""The ``--metric`` registry: one :class:`MetricSpec` per named convention (``uniad``, ``stp3``, ``navitrace``, ...).

A spec carries everything a caller needs, so no caller branches on a family name:

* its :class:`MetricFamily` (metrics layer, pure): the domain it scores, the result type, the quantities a result
  reports with their units, the headline quantity and the metric a domain falls back to;
* its :class:`Evaluation` (bound by the evaluation layer, :func:`bind_evaluation`): the evaluator (prediction and
  GT sources in, one report per (metric, prediction set) out), the console / markdown table and the tidy
  ``summary.csv`` rows.

Specs are registered by the modules that define the presets (:mod:`rbencore_nav.metrics.planning.scoring`,
:mod:`rbencore_nav.metrics.navitrace.scoring`; the first lookup imports them, :data:`BUILTIN_MODULES`). The
evaluations are bound when :mod:`rbencore_nav.evaluation.planning` / :mod:`rbencore_nav.evaluation.navitrace` are
imported (a lower layer receives the higher one's callables, it never imports them); :mod:`rbencore_nav.api`
imports both.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from rbencore_nav.core.registry import Registry

BUILTIN_MODULES = ("rbencore_nav.metrics.planning.scoring", "rbencore_nav.metrics.navitrace.scoring")


@dataclass(frozen=True)
class Quantity:
    """One reported number of a result.

    Attributes:
        quantity: What is measured (``l2``, ``collision``, ``score``).
        group: Where (``1s`` .. ``avg`` for planning horizons; ``overall`` or an embodiment for NaviTrace).
        value: The number (None when undefined, e.g. nothing was scored).
        unit: ``m``, ``percent`` or ``score`` (0-100, 100 = the expert's path).
    """

    quantity: str
    group: str
    value: float | None
    unit: str


@dataclass(frozen=True)
class MetricFamily:
    """What the metrics of one family share (pure: no file, no table).

    Attributes:
        name: ``planning`` or ``navitrace`` (echoed as ``kind`` in every result; never dispatched on).
        domain: The demonstration domain it scores (``driving`` / ``navigation``, as ``Demonstration.domain``).
        result_type: The aggregate record of one evaluation (``PlanningResult``, ``NaviTraceSummary``); it has
            ``to_dict()`` and ``from_dict()``.
        quantities: ``(result, preset) -> [Quantity]``: the reported numbers with units (``result`` may be None:
            nothing was scored; the values are then None).
        headline: ``(quantity, group)`` a study reports per cell and fits for K.
        fallback_metric: The metric a recipe of ``domain`` is scored with when its ``eval.metrics`` names none of
            this family (None: that is an error).
    """

    name: str
    domain: str
    result_type: type
    quantities: Callable[[Any, Any], list[Quantity]]
    headline: tuple[str, str]
    fallback_metric: str | None = None


@dataclass(frozen=True)
class Evaluation:
    """How the evaluation layer scores and shows a family (bound with :func:`bind_evaluation`).

    Attributes:
        evaluate: ``(specs, preds {name: source}, gt source, options) -> [EvalReport]`` (specs outer, prediction
            sets inner; see :mod:`rbencore_nav.evaluation.planning` / :mod:`rbencore_nav.evaluation.navitrace`).
        table: ``reports of one metric -> TableData`` (console and ``summary.md``).
        summary_rows: ``report -> [row]`` of the tidy ``summary.csv``.
        load_gt: ``(gt source, options) -> gt``: the GT read once for repeated evaluations with the same options
            (planning: the loaded bundle, restricted to ``options.sample_ids``; NaviTrace: the parquet path, which
            each evaluation streams).
    """

    evaluate: Callable[..., list[Any]]
    table: Callable[[Sequence[Any]], Any]
    summary_rows: Callable[[Any], list[dict[str, Any]]]
    load_gt: Callable[[Any, Any], Any]


EVALUATIONS: dict[str, Evaluation] = {}


def bind_evaluation(family: MetricFamily, evaluation: Evaluation) -> None:
    """Attach the evaluation layer's evaluator and tables to ``family`` (idempotent for the same object)."""
    bound = EVALUATIONS.get(family.name)
    if bound is not None and bound is not evaluation:
        raise ValueError(f"metric family {family.name!r} already has an evaluation")
    EVALUATIONS[family.name] = evaluation


@dataclass(frozen=True)
class MetricSpec:
    """A registered metric convention.

    Attributes:
        name: Registry name used by ``--metric``.
        family: The :class:`MetricFamily` (decides the inputs, the result type, the tables).
        preset: Frozen dataclass holding every parameter of the convention (has ``to_dict()``).
        description: One line for ``list-metrics``.
        version: Metric-definition version; bump when numbers could change.
    """

    name: str
    family: MetricFamily
    preset: Any
    description: str
    version: str = "1"

    @property
    def kind(self) -> str:
        """The family name (``planning`` / ``navitrace``), as echoed in results."""
        return self.family.name

    @property
    def evaluation(self) -> Evaluation:
        """The family's bound :class:`Evaluation`.

        Raises:
            LookupError: The evaluation module was not imported (import :mod:`rbencore_nav.api`).
        """
        try:
            return EVALUATIONS[self.family.name]
        except KeyError:
            raise LookupError(f"metric {self.name!r}: no evaluation bound for family {self.family.name!r}; import "
                              "rbencore_nav.api (or the family's rbencore_nav.evaluation module) first") from None

    def to_dict(self) -> dict[str, Any]:
        """Name, kind, version, description and the preset's parameters (echoed by every result)."""
        return {"name": self.name, "kind": self.kind, "version": self.version, "description": self.description,
                "parameters": self.preset.to_dict()}


METRICS: Registry[MetricSpec] = Registry("metric")


def register_metric(spec: MetricSpec) -> MetricSpec:
    """Register ``spec``; duplicates are refused."""
    if not isinstance(spec.family, MetricFamily):
        raise TypeError(f"metric {spec.name!r}: family must be a MetricFamily, got {type(spec.family).__name__}")
    return METRICS.register(spec.name, spec)


def load_builtin_metrics() -> None:
    """Import the modules that register the built-in presets (idempotent)."""
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)


def get_metric(name: str | MetricSpec) -> MetricSpec:
    """Look up a metric by name (a spec is returned unchanged; ``KeyError`` lists the valid names)."""
    if isinstance(name, MetricSpec):
        return name
    if not isinstance(name, str):
        raise TypeError(f"metric: expected a metric name or MetricSpec, got {type(name).__name__}")
    load_builtin_metrics()
    return METRICS.get(name)


def get_metric_of(name: str | MetricSpec, family: MetricFamily) -> MetricSpec:
    """:func:`get_metric`, refusing a metric of another family (``ValueError`` naming both)."""
    spec = get_metric(name)
    if spec.family is not family:
        raise ValueError(f"metric {spec.name!r} is a {spec.kind!r} metric, not {family.name!r}")
    return spec


def preset_of(name: Any, preset_type: type) -> Any:
    """The preset registered as ``name``, which must be a ``preset_type`` (an instance is returned unchanged).

    Raises:
        KeyError: Unknown name (the message lists the valid names).
        ValueError: The metric's preset is of another type (another family).
    """
    if isinstance(name, preset_type):
        return name
    spec = get_metric(name)
    if not isinstance(spec.preset, preset_type):
        raise ValueError(f"metric {spec.name!r} is a {spec.kind!r} metric, not a {preset_type.__name__}")
    return spec.preset


def list_metrics() -> list[MetricSpec]:
    """All registered metrics in registration order."""
    load_builtin_metrics()
    return [METRICS.get(n) for n in METRICS.names()]


def metrics_for_domain(domain: str) -> list[MetricSpec]:
    """The registered metrics that score demonstrations of ``domain`` (``driving`` / ``navigation``)."""
    return [s for s in list_metrics() if s.family.domain == domain]


def family_for_domain(domain: str) -> MetricFamily:
    """The metric family that scores ``domain`` (``ValueError`` when none does)."""
    families = {s.family.name: s.family for s in metrics_for_domain(domain)}
    if len(families) != 1:
        raise ValueError(f"domain {domain!r}: expected one metric family, found {sorted(families) or 'none'}")
    return next(iter(families.values()))


def as_list(value: Any, argument: str, item_types: tuple[type, ...] = (str,)) -> list[Any]:
    """``value`` as a list whose items are ``item_types``; a bare string where a list is meant is refused.

    Raises:
        TypeError: ``value`` is a string or bytes, not iterable, or holds another type (the message names
            ``argument``).
    """
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{argument}: expected a list, got the string {value!r} (write [{value!r}])")
    try:
        items = list(value)
    except TypeError:
        raise TypeError(f"{argument}: expected a list, got {type(value).__name__}") from None
    bad = [type(v).__name__ for v in items if not isinstance(v, item_types)]
    if bad:
        raise TypeError(f"{argument}: expected items of type {' or '.join(t.__name__ for t in item_types)}, "
                        f"got {bad[0]}")
    return items


def as_specs(value: Any, argument: str = "metrics") -> list[MetricSpec]:
    """A list of metric names / specs resolved to specs (a bare string is refused: see :func:`as_list`)."""
    return [get_metric(v) for v in as_list(value, argument, (str, MetricSpec))]
