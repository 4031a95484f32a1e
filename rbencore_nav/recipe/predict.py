"""Prediction with a trained run: generate reasoning + action, parse, write evaluation-ready files.

Outputs (``predict_run``):
    * driving: ``predictions.jsonl``, one ``{"token", "trajectory", "parse_failed", "error"}`` row per
      demonstration; an answer that did not parse gets the stationary trajectory (the paper's protocol) with
      ``parse_failed: true``, so ``rbencore-nav eval`` scores it AND counts it as a fallback;
    * navigation: ``predictions.jsonl`` ``{"sample_id", "embodiment", "trace"}`` (``trace`` null when unparseable);
    * ``per_sample.jsonl``: demo id, generated text, generated tokens, latency, parse failure + reason, and the
      primitives found in the generated reasoning;
    * ``predict.json``: counts (parse failures, mean tokens, latency), mode, run, env block.

``predict_run`` and ``predict_zero_shot`` return a :class:`PredictResult`: the folder, the summary and the parsed
predictions in memory (callers use them directly; the files are the artifacts).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import atomic_write_json, env_block
from rbencore_nav.core.records import DRIVING_HORIZON, Demonstration, write_jsonl
from rbencore_nav.recipe.config import ModelConfig, PredictConfig

log = logging.getLogger(__name__)
MODES = {"reason": "prior", "forced": "forced", "noreason": "noreason", "zeroshot": "zeroshot"}
"""Prediction mode -> sequence kind: ``reason`` (reasoning then action), ``forced`` (action forcing),
``noreason`` (the no-reasoning format), ``zeroshot`` (native chain-of-thought prompt, for a base checkpoint)."""


@dataclass(frozen=True)
class Prediction:
    """One parsed prediction.

    Attributes:
        demo_id: Demonstration id.
        action: Driving ``(6, 2)`` metres (zeros on parse failure); navigation ``(n, 2)`` normalised or None.
        parse_failed: Whether the action could not be parsed.
        reason: Parse-failure reason ("" when parsed).
        text: The generated text.
        n_tokens: Generated tokens.
        latency_s: Per-sample latency: the batched generate call's wall time over its batch size (seconds).
        primitives: Primitive names found in the generated reasoning.
        hit_cap: Generation stopped at the token budget.
    """

    demo_id: str
    action: np.ndarray | None
    parse_failed: bool
    reason: str
    text: str
    n_tokens: int
    latency_s: float
    primitives: tuple[str, ...]
    hit_cap: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"demo_id": self.demo_id, "action": None if self.action is None else np.asarray(self.action).tolist(),
                "parse_failed": self.parse_failed, "reason": self.reason, "text": self.text,
                "n_tokens": self.n_tokens, "latency_s": self.latency_s, "primitives": list(self.primitives),
                "hit_cap": self.hit_cap}


@dataclass(frozen=True)
class PredictResult:
    """What a prediction run made.

    Attributes:
        out_dir: The output folder (``predictions.jsonl``, ``per_sample.jsonl``, ``predict.json``).
        predictions: The parsed predictions, in the demonstrations' order.
        summary: Counts (parse failures, cap hits, mean tokens, latency) and the run's metadata (``predict.json``
            without its env block).
    """

    out_dir: Path
    predictions: tuple[Prediction, ...]
    summary: Mapping[str, Any]

    @property
    def predictions_file(self) -> Path:
        """The evaluation input, ``predictions.jsonl``."""
        return self.out_dir / "predictions.jsonl"

    def primitive_rates(self, names: Sequence[str]) -> dict[str, float]:
        """Fraction of the generated answers whose reasoning contains each primitive of ``names``."""
        return {n: sum(n in p.primitives for p in self.predictions) / max(len(self.predictions), 1) for n in names}


def _parse_driving(text: str, demo: Demonstration, action_format: str) -> tuple[np.ndarray, bool, str]:
    """The planned trajectory in metres (decoded from ``action_format``; a parse failure stays the stationary
    fallback, zeros, in metres)."""
    from rbencore_nav.encore.action_format import decode_action
    from rbencore_nav.encore.parse import parse_trajectory

    p = parse_trajectory(text, DRIVING_HORIZON, demo.domain)
    return (p.traj if p.parse_failed else decode_action(p.traj, demo, action_format)), p.parse_failed, p.reason


def _parse_navigation(text: str, demo: Demonstration, action_format: str) -> tuple[np.ndarray | None, bool, str]:
    """The trace after the action header (``None`` when there is none that parses)."""
    from rbencore_nav.encore.sequences import split_output
    from rbencore_nav.metrics.navitrace.parse import parse_trace

    _, action = split_output(text, demo.domain)
    trace = parse_trace(action) if action else None
    return trace, trace is None, "" if trace is not None else "no parseable trace after the action header"


def _driving_row(p: Prediction, demo: Demonstration) -> dict[str, Any]:
    """A ``predictions.jsonl`` row in the planning evaluation's format."""
    return {"token": p.demo_id, "trajectory": np.asarray(p.action).tolist(), "parse_failed": p.parse_failed,
            "error": p.reason}


def _navigation_row(p: Prediction, demo: Demonstration) -> dict[str, Any]:
    """A ``predictions.jsonl`` row in the NaviTrace evaluation's format."""
    return {"sample_id": demo.meta.get("sample_id", p.demo_id.split("|")[0]), "embodiment": demo.context.embodiment,
            "trace": None if p.action is None else np.asarray(p.action).tolist()}


#: Per domain: the action parser of a generated answer and the evaluation row of a prediction.
DOMAIN_OUTPUTS: dict[str, tuple[Any, Any]] = {"driving": (_parse_driving, _driving_row),
                                               "navigation": (_parse_navigation, _navigation_row)}


def _parse(text: str, demo: Demonstration, types: Sequence[Any], action_format: str = "metres"
           ) -> tuple[np.ndarray | None, bool, str, tuple[str, ...]]:
    """``(action, parse_failed, reason, primitive names)`` of one answer."""
    from rbencore_nav.encore.parse import parse_reasoning

    action, failed, reason = DOMAIN_OUTPUTS[demo.domain][0](text, demo, action_format)
    return action, failed, reason, parse_reasoning(text, types, demo.domain).names


def predict_demos(reasoner: Any, demos: Sequence[Demonstration], *, mode: str = "reason",
                  max_new_tokens: int | None = None, batch_size: int = 16) -> list[Prediction]:
    """Greedy generation for ``demos`` with a loaded reasoner, parsed into actions.

    Args:
        reasoner: A :class:`~rbencore_nav.models.reasoner.Qwen3VLReasoner`.
        demos: Demonstrations (only their context is used).
        mode: ``reason`` (reasoning then action), ``forced`` (action forcing) or ``noreason``.
        max_new_tokens: Generation cap.
        batch_size: Demos per generate call.
    """
    if mode not in MODES:
        raise KeyError(f"unknown prediction mode {mode!r}; valid: {', '.join(MODES)}")
    gens = reasoner.generate(list(demos), MODES[mode], max_new_tokens=max_new_tokens, batch_size=batch_size)
    out = []
    for demo, g in zip(demos, gens, strict=True):
        action, failed, reason, names = _parse(g.text, demo, reasoner.types, reasoner.config.action_format)
        out.append(Prediction(demo.id, action, failed, reason, g.text, g.n_new_tokens, g.latency_s, names, g.hit_cap))
    return out


def write_predictions(preds: Sequence[Prediction], demos: Sequence[Demonstration], out_dir: str | Path,
                      meta: dict[str, Any]) -> dict[str, Any]:
    """Write the evaluation inputs, per-sample rows and ``predict.json``; returns the summary."""
    out = Path(out_dir)
    by_id = {d.id: d for d in demos}
    domain = demos[0].domain if demos else "driving"
    row = DOMAIN_OUTPUTS[domain][1]
    write_jsonl(out / "predictions.jsonl", [row(p, by_id[p.demo_id]) for p in preds])
    write_jsonl(out / "per_sample.jsonl", preds)
    n = max(len(preds), 1)
    summary = {"n_samples": len(preds), "n_parse_failed": sum(p.parse_failed for p in preds),
               "n_hit_cap": sum(p.hit_cap for p in preds),
               "mean_tokens": sum(p.n_tokens for p in preds) / n,
               "mean_latency_s": sum(p.latency_s for p in preds) / n,
               "total_generate_s": sum(p.latency_s for p in preds), **meta}
    atomic_write_json(out / "predict.json", {**summary, "env": env_block(meta)})
    return summary


def load_run_reasoner(run_dir: str | Path) -> Any:
    """The trained reasoner of ``run_dir``, loaded for inference (LoRA merged): what every prediction of that run
    uses (load it once and pass it as ``reasoner`` to predict several modes and the closed loop)."""
    from rbencore_nav.models.reasoner import Qwen3VLReasoner

    return Qwen3VLReasoner.load(run_dir, trainable=False)


def run_predictions(run_dir: str | Path, demos: Sequence[Demonstration], *, mode: str = "reason",
                    max_new_tokens: int | None = None, batch_size: int = 16, reasoner: Any = None
                    ) -> tuple[list[Prediction], dict[str, Any]]:
    """Predict ``demos`` with the reasoner of ``run_dir`` (a progress bar per generate call when on a terminal;
    greedy decoding, so the outputs do not depend on how the calls are split).

    Args:
        run_dir: The trained run.
        demos: Demonstrations to answer.
        mode: A prediction mode of :data:`MODES` (not ``zeroshot``).
        max_new_tokens: Generation cap (default: the reasoner's).
        batch_size: Demos per generate call.
        reasoner: The run's reasoner already loaded (:func:`load_run_reasoner`); loaded from ``run_dir`` when None.

    Returns:
        ``(predictions, meta)``: the predictions in ``demos`` order and the metadata :func:`write_predictions` records.
    """
    from rbencore_nav.core.progress import progress_bar

    if reasoner is None:
        reasoner = load_run_reasoner(run_dir)
    preds: list[Prediction] = []
    with progress_bar(len(demos), desc=f"predict ({mode})", unit="demo") as bar:
        for s in range(0, len(demos), batch_size):
            chunk = demos[s:s + batch_size]
            preds += predict_demos(reasoner, chunk, mode=mode, max_new_tokens=max_new_tokens, batch_size=batch_size)
            bar.update(len(chunk))
    meta = {"run_dir": str(run_dir), "mode": mode, "max_new_tokens": max_new_tokens,
            "device": str(reasoner.device), "dtype": str(reasoner.dtype)}
    return preds, meta


def predict_run(run_dir: str | Path, demos: Sequence[Demonstration], out_dir: str | Path, predict: PredictConfig, *,
                mode: str = "reason", reasoner: Any = None) -> PredictResult:
    """Predict ``demos`` with the trained run ``run_dir`` and write the outputs to ``out_dir``.

    Args:
        run_dir: The trained run.
        demos: Demonstrations to answer.
        out_dir: Output folder.
        predict: The recipe's ``predict`` section (generation cap, batch size).
        mode: A prediction mode of :data:`MODES` (not ``zeroshot``).
        reasoner: The run's reasoner already loaded (:func:`load_run_reasoner`); loaded from ``run_dir`` when None.

    Returns:
        The :class:`PredictResult`.
    """
    preds, meta = run_predictions(run_dir, demos, mode=mode, max_new_tokens=predict.max_new_tokens,
                                  batch_size=predict.batch_size, reasoner=reasoner)
    return PredictResult(Path(out_dir), tuple(preds), write_predictions(preds, demos, out_dir, meta))


def predict_zero_shot(base: str | Path, demos: Sequence[Demonstration], out_dir: str | Path, predict: PredictConfig,
                      *, model: ModelConfig | None = None, types: Sequence[Any] | None = None) -> PredictResult:
    """The zero-shot baseline: the BASE checkpoint (no trained adapter) answering the native chain-of-thought
    prompt (sequence kind ``zeroshot``); answers that do not parse are fallbacks, counted like everywhere.

    Args:
        base: A local base checkpoint folder (Qwen3-VL, or the tiny demo base).
        demos: Demonstrations to answer (one domain).
        out_dir: Output folder (``predictions.jsonl``, ``per_sample.jsonl``, ``predict.json``).
        predict: The recipe's ``predict`` section (generation cap, demos per generate call).
        model: The recipe's ``model`` section (its image pixel budget); None: the reasoner's defaults.
        types: Primitive types recognised in the answers (default: the domain's built-in set).

    Returns:
        The :class:`PredictResult`.
    """
    from rbencore_nav.core.records import primitive_set
    from rbencore_nav.models.reasoner import Qwen3VLReasoner

    if not demos:
        raise ValueError("predict zero-shot: no demonstrations")
    domain = demos[0].domain
    pixels = {} if model is None else {"min_pixels": model.min_pixels, "max_pixels": model.max_pixels}
    # a fresh LoRA adapter is the identity (LoRA B = 0): the answers are the base checkpoint's own
    reasoner = Qwen3VLReasoner.create(base, primitive_types=tuple(types or primitive_set(domain)), domain=domain,
                                      max_new_tokens=predict.max_new_tokens, **pixels)
    reasoner.merge_for_inference()
    preds = predict_demos(reasoner, demos, mode="zeroshot", max_new_tokens=predict.max_new_tokens,
                          batch_size=predict.batch_size)
    meta = {"base": str(base), "mode": "zeroshot", "max_new_tokens": predict.max_new_tokens,
            "device": str(reasoner.device), "dtype": str(reasoner.dtype)}
    return PredictResult(Path(out_dir), tuple(preds), write_predictions(preds, demos, out_dir, meta))


def make_predict_fn(run_dir: str | Path, forced: bool = False, *, max_new_tokens: int | None = None,
                    batch_size: int = 32, reasoner: Any = None) -> Callable[[list[Demonstration]], list[Any]]:
    """A closed-loop ``predict_fn(demos) -> list[PlanOutput]`` backed by a trained run (one batched call).

    Args:
        run_dir: The trained run.
        forced: Answer with action forcing.
        max_new_tokens: Generation cap (default: the reasoner's).
        batch_size: Demos per generate call.
        reasoner: The run's reasoner already loaded (:func:`load_run_reasoner`); loaded from ``run_dir`` when None.
    """
    from rbencore_nav.sim.planners import PlanOutput

    if reasoner is None:
        reasoner = load_run_reasoner(run_dir)
    mode = "forced" if forced else "reason"

    def predict_fn(demos: list[Demonstration]) -> list[Any]:
        preds = predict_demos(reasoner, demos, mode=mode, max_new_tokens=max_new_tokens, batch_size=batch_size)
        return [PlanOutput(np.asarray(p.action), p.parse_failed, p.n_tokens, p.latency_s) for p in preds]

    return predict_fn
