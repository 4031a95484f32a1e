"""The one evaluation path: metric specs + prediction sets + a GT source -> one :class:`EvalReport` each.

:func:`evaluate_reports` hands the specs to their family's evaluator (``spec.evaluation.evaluate``:
:func:`rbencore_nav.evaluation.planning.evaluate_planning_sets` or
:func:`rbencore_nav.evaluation.navitrace.evaluate_navitrace_sets`); importing this module binds both families'
evaluations to the metric registry. ``rbencore_nav.api.evaluate`` (and so ``rbencore-nav eval``), the demo and the
studies all score through it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from rbencore_nav.evaluation import navitrace as _navitrace  # noqa: F401 - binds the NaviTrace evaluation
from rbencore_nav.evaluation import planning as _planning  # noqa: F401 - binds the planning evaluation
from rbencore_nav.evaluation.report import DEFAULT_OPTIONS, EvalOptions, EvalReport
from rbencore_nav.metrics.registry import MetricSpec, as_specs


def _one_family(specs: Sequence[str | MetricSpec]) -> list[MetricSpec]:
    resolved = as_specs(specs, "metrics")
    if not resolved:
        raise ValueError("metrics: no metric given")
    families = list(dict.fromkeys(s.family for s in resolved))
    if len(families) > 1:
        raise ValueError(f"metrics {[s.name for s in resolved]} mix the families {[f.name for f in families]}, "
                         "whose predictions and GT differ; evaluate each family apart")
    return resolved


def load_gt(specs: Sequence[str | MetricSpec], gt: Any, options: EvalOptions = DEFAULT_OPTIONS) -> Any:
    """The GT of ``specs``' family read once, for several :func:`evaluate_reports` calls with the same options
    (planning: the loaded bundle restricted to ``options.sample_ids``; NaviTrace: the parquet path)."""
    return _one_family(specs)[0].evaluation.load_gt(gt, options)


def evaluate_reports(specs: Sequence[str | MetricSpec], preds: Mapping[str, Any], gt: Any,
                     options: EvalOptions = DEFAULT_OPTIONS) -> list[EvalReport]:
    """Score ``preds`` against ``gt`` with every metric of ``specs`` (all of one family: they share the inputs).

    Args:
        specs: Metric names or specs (a list; a bare string is refused).
        preds: ``{name: predictions}`` in a form the family's evaluator reads (a file path always works).
        gt: The family's GT source (planning: bundle / reference folder or ``PlanningGT``; NaviTrace: parquet).
        options: Loading and counting options.

    Returns:
        One report per (metric, prediction set), metrics outer, in the order given.

    Raises:
        TypeError: ``specs`` is a bare string.
        ValueError: ``specs`` is empty or mixes families (their inputs differ: evaluate each family apart).
    """
    resolved = _one_family(specs)
    return resolved[0].evaluation.evaluate(resolved, preds, gt, options)
