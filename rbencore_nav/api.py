"""The Python entry point: score predictions from a notebook or a script with the registered metrics.

Everything here is what ``rbencore-nav eval`` runs (the command line is a thin layer over :func:`evaluate`):

    >>> from rbencore_nav.api import evaluate, sample_path
    >>> nusc = sample_path("nuscenes")
    >>> result = evaluate(["uniad", "stp3"], nusc / "preds" / "noisy_gt.json", nusc / "eval_bundle")
    >>> [round(r.value("l2", "avg"), 2) for r in result]
    [0.39, 0.24]

* :func:`evaluate` takes one metric name or a list of them (all of one family: planning or NaviTrace), the
  predictions and the GT, and returns an :class:`EvalResult` (``.to_frame()``, ``.to_dict()``, the typed
  :class:`~rbencore_nav.evaluation.report.EvalReport` of each (prediction, metric)).
* :func:`sample_path` finds the bundled samples (``nuscenes``, ``navitrace``) inside the installed package.
* :func:`metric_names` lists the registered metrics (``rbencore-nav list-metrics``).
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from os import PathLike
from pathlib import Path
from typing import Any

from rbencore_nav.evaluation.evaluate import evaluate_reports
from rbencore_nav.evaluation.report import EvalOptions, EvalReport
from rbencore_nav.metrics.registry import MetricSpec, as_specs, list_metrics

logger = logging.getLogger(__name__)

SAMPLES = ("nuscenes", "navitrace")
PANDAS_EXTRA = "pandas"


def sample_path(name: str = "") -> Path:
    """The folder of a bundled sample inside the installed package (``importlib.resources``).

    Args:
        name: ``"nuscenes"`` (Agent-Driver-format sample: ``eval_bundle/``, ``metrics/`` reference pickles,
            ``preds/*.json``), ``"navitrace"`` (parquet sample, ``preds/*.jsonl``), or ``""`` for the samples root.

    Raises:
        ValueError: Unknown sample name.
        FileNotFoundError: The installed package has no such folder.
    """
    if name and name not in SAMPLES:
        raise ValueError(f"sample_path: unknown sample {name!r}; valid: {', '.join(SAMPLES)}")
    path = Path(str(resources.files("rbencore_nav").joinpath("data", "samples", *([name] if name else []))))
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: the bundled sample is not installed")
    return path


def metric_names() -> list[str]:
    """The registered metric names, in registration order."""
    return [s.name for s in list_metrics()]


@dataclass(frozen=True)
class EvalResult:
    """The reports of one :func:`evaluate` call, metrics outer, prediction sets inner.

    Attributes:
        reports: One :class:`~rbencore_nav.evaluation.report.EvalReport` per (metric, prediction set): typed
            counts (``report.counts.n_valid``), the family's result record (``report.result``), the reported
            numbers (``report.value("l2", "avg")``) and the per-sample rows.
    """

    reports: tuple[EvalReport, ...]

    def __iter__(self) -> Iterator[EvalReport]:
        return iter(self.reports)

    def __len__(self) -> int:
        return len(self.reports)

    def report(self, metric: str, prediction: str) -> EvalReport:
        """The report of ``metric`` on the prediction set ``prediction`` (``KeyError`` lists what there is)."""
        for r in self.reports:
            if (r.metric, r.pred_name) == (metric, prediction):
                return r
        raise KeyError(f"no report for ({metric!r}, {prediction!r}); have "
                       f"{[(r.metric, r.pred_name) for r in self.reports]}")

    def records(self) -> list[dict[str, Any]]:
        """The flat record of each report (``docs/metrics.md``, "The flat record")."""
        return [r.record() for r in self.reports]

    def to_dict(self) -> dict[str, Any]:
        """``{"records": [flat record], "results": [EvalReport.to_dict()]}`` (JSON-ready apart from NaN)."""
        return {"records": self.records(), "results": [r.to_dict() for r in self.reports]}

    def to_frame(self) -> Any:
        """The flat records as a ``pandas.DataFrame``, one row per (prediction, metric).

        Raises:
            ImportError: pandas is not installed (the message names the extra to install).
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(f'EvalResult.to_frame needs pandas: pip install "rbencore-nav[{PANDAS_EXTRA}]" '
                              "(or use .to_dict())") from None
        return pd.DataFrame(self.records())


def evaluate(metrics: str | MetricSpec | Sequence[str | MetricSpec], pred: Any, gt: Any, *, name: str | None = None,
             allow_pickle: bool = False, allow_missing: bool = False, exclude_fallback: bool = False,
             split: str | None = "validation", sample_ids: Collection[str] | None = None) -> EvalResult:
    """Score predictions with one or several registered metrics of one family.

    Args:
        metrics: A metric name (``"uniad"``), a spec, or a list of them (``["uniad", "stp3"]``); all planning or
            all NaviTrace.
        pred: The predictions: a file path (planning ``.json`` / ``.jsonl`` / ``.pkl``; NaviTrace ``.jsonl``);
            planning ``{token: (6, 2) array}`` or an ``(N, 6, 2)`` array in GT token order; NaviTrace
            ``{(sample_id, embodiment): (n, 2) trace}`` (normalised image coordinates); or several named sets,
            ``{name: path or dict}``.
        gt: The GT: planning bundle or reference folder (or a loaded ``PlanningGT``); NaviTrace parquet folder.
        name: Name of a single prediction set (default: the file stem, or ``pred``).
        allow_pickle: Allow pickle inputs (unpickling can run code).
        allow_missing: Count GT rows without a prediction instead of failing.
        exclude_fallback: Planning: leave fallback rows (answers that did not parse) unscored.
        split: NaviTrace split (``None``: every split).
        sample_ids: Score only these samples: planning tokens or NaviTrace scenario ids (a list; a bare string is
            refused).

    Returns:
        The :class:`EvalResult`.

    Raises:
        TypeError: A bare string for ``sample_ids``, or inputs of a type no evaluator reads.
        ValueError: Unknown or mixed metrics, malformed inputs (the message names the file / token / field).
    """
    specs = [metrics] if isinstance(metrics, (str, MetricSpec)) else as_specs(metrics, "metrics")
    options = EvalOptions(allow_pickle=allow_pickle, allow_missing=allow_missing, exclude_fallback=exclude_fallback,
                          split=split, sample_ids=sample_ids)
    return EvalResult(tuple(evaluate_reports(specs, prediction_sets(pred, name), gt, options)))


def prediction_sets(pred: Any, name: str | None = None) -> dict[str, Any]:
    """``pred`` as ``{name: predictions}``: a mapping whose values are all paths or dicts is several named sets;
    anything else is one set named ``name`` (default: a path's stem, else ``pred``).

    Raises:
        ValueError: ``name`` given with several named sets.
    """
    if isinstance(pred, Mapping) and pred and all(isinstance(k, str) for k in pred) and all(
            isinstance(v, (str, PathLike, Mapping)) for v in pred.values()):
        if name is not None:
            raise ValueError("name: names a single prediction set; several named sets were given")
        return dict(pred)
    if isinstance(pred, (str, PathLike)):
        return {name or Path(pred).stem: pred}
    return {name or "pred": pred}
