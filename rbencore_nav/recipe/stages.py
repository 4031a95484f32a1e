"""The recipe's stages as data, and the functions that run them.

Stages (paper Alg. 1-2, Sec. IV; baselines of Sec. V):
    * ``warmstart``  jointly train prior + posterior on the Reasoning-Dropout mixture (prior and posterior
      formats of the same traces, one model) -> the ``random`` baseline (the warmstarted prior) and M_pq;
    * ``refine``     SIR over K posterior samples per training demonstration (:func:`run_refine`);
    * ``bootstrap``  a FRESH adapter from the base initialisation on the refined traces (prior format);
    * ``all``        baseline: every primitive, prior format;
    * ``noreason``   baseline: ``prompt(C) -> A``;
    * ``all_noreason`` baseline: the ``all`` run's adapter trained further on ``prompt(C) -> A`` (reasoning-free
      post-training, so that action forcing is in-distribution for an all-primitives model).
Every training stage but ``all_noreason`` starts from the base checkpoint with a fresh LoRA; all share ``cfg.train``
(the same step budget ``train.max_steps``; the warm start may set its own, ``warmstart.steps``).
Each stage writes into its run directory: ``adapter/``, ``stage.json`` (report, resolved config, env block).
A finished stage (``stage.json`` holding the content hash of the same identity, the rule of
:func:`rbencore_nav.core.provenance.check_cache`) is skipped when run again. The run functions return what the stage
made (:class:`StageResult`, :class:`RefineResult`: the folder, the record, the refined traces in memory).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rbencore_nav.core.locks import folder_lock
from rbencore_nav.core.provenance import (
    atomic_write_json,
    check_cache,
    config_hash,
    env_block,
    file_digest,
    identity_record,
)
from rbencore_nav.core.records import PrimitiveType, ReasoningTrace
from rbencore_nav.recipe.config import RecipeConfig
from rbencore_nav.recipe.data import DataBundle

if TYPE_CHECKING:
    from rbencore_nav.encore.runner import RefineSettings

log = logging.getLogger(__name__)
STAGE_FILE = "stage.json"


@dataclass(frozen=True)
class StageResult:
    """What a stage made.

    Attributes:
        stage: The stage name (:data:`STAGES`, or ``"refine"``).
        run_dir: Its run folder (``adapter/``, ``stage.json``, ``log.txt``).
        record: The content of ``stage.json`` (sequence counts and facts, training report, resolved config, its
            hash, env block).
        reused: The stage had finished before with the same identity and was skipped.
    """

    stage: str
    run_dir: Path
    record: Mapping[str, Any]
    reused: bool

    @property
    def config_hash(self) -> str:
        """The content hash of the stage's identity (what its output depends on)."""
        return str(self.record["config_hash"])

    def to_dict(self) -> dict[str, Any]:
        """The record plus ``run_dir`` and ``reused``."""
        return {**self.record, "run_dir": str(self.run_dir), "reused": self.reused}


@dataclass(frozen=True)
class RefinedTraces:
    """A refine run's merged output: the file and its records in memory.

    Attributes:
        path: ``refined.jsonl``.
        records: Its :class:`~rbencore_nav.encore.refine.RefineRecord` objects, in the training demonstrations' order.
    """

    path: Path
    records: tuple[Any, ...]

    @classmethod
    def read(cls, path: str | Path) -> RefinedTraces:
        """Read a ``refined.jsonl`` (a finished refine run's, or one given on the command line)."""
        from rbencore_nav.encore.runner import read_refined

        return cls(Path(path), tuple(read_refined(path, ReasoningTrace.from_dict)))


@dataclass(frozen=True)
class RefineResult(StageResult):
    """What a refine stage made (``stage`` is ``"refine"``).

    Attributes:
        record: Rank 0: the content of ``stage.json`` (counts, ``primitive_stats``, resolved config, its hash, env
            block); other ranks: ``{"rank", "shard"}``.
        refined: The merged refined traces (rank 0; None on the other ranks, which write only their shard).
    """

    refined: RefinedTraces | None = None


@dataclass(frozen=True)
class StageSpec:
    """A training stage: how its sequences (and facts about them, recorded in ``stage.json``) are built from the
    data (and, for bootstrap, the refined set)."""

    name: str
    description: str
    build: Callable[[RecipeConfig, DataBundle, RefinedTraces | None], tuple[list, dict[str, Any]]]
    parent: str | None = None
    """The stage whose trained adapter this one continues (None: a fresh LoRA on the base checkpoint)."""


def _warmstart_sequences(cfg: RecipeConfig, data: DataBundle, _refined: RefinedTraces | None
                         ) -> tuple[list, dict[str, Any]]:
    from rbencore_nav.encore.dropout import build_warmstart

    ws = build_warmstart(data.train, data.types, cfg.warmstart.d, cfg.warmstart.m, cfg.seed,
                         shuffle=cfg.warmstart.shuffle)
    log.debug("warmstart keep rates: %s", {k: round(v, 3) for k, v in ws.keep_rate.items()})
    n_traces = len(ws.prior) + len(ws.posterior)
    return ws.to_sequences(data.train, cfg.data.action_format), {"keep_rate": dict(ws.keep_rate), "n_traces": n_traces,
                                         "n_prior": len(ws.prior), "n_posterior": len(ws.posterior)}


def _all_sequences(cfg: RecipeConfig, data: DataBundle, _refined: RefinedTraces | None
                   ) -> tuple[list, dict[str, Any]]:
    from rbencore_nav.encore.dropout import all_primitives_sequences

    return all_primitives_sequences(data.train, data.types, "prior", cfg.data.action_format), {}


def _noreason_sequences(cfg: RecipeConfig, data: DataBundle, _refined: RefinedTraces | None
                        ) -> tuple[list, dict[str, Any]]:
    from rbencore_nav.encore.dropout import no_reasoning

    return no_reasoning(data.train, cfg.data.action_format), {}


def _bootstrap_sequences(cfg: RecipeConfig, data: DataBundle, refined: RefinedTraces | None
                         ) -> tuple[list, dict[str, Any]]:
    """The prior sequences of the drawn candidates: a well-formed one in its canonical rendering (identical to its
    text), one that is not well formed as its sampled text (exact SIR keeps what was sampled)."""
    from rbencore_nav.encore.sequences import render

    if refined is None:
        raise ValueError("stage 'bootstrap' needs the refined traces (--refined runs/<refine>/refined.jsonl)")
    by_id = {d.id: d for d in data.train}
    seqs, n_malformed = [], 0
    for rec in refined.records:
        if rec.demo_id not in by_id:
            raise ValueError(f"{refined.path}: refined demo {rec.demo_id!r} is not among the training "
                             "demonstrations")
        drawn = rec.drawn
        text = None if drawn.well_formed or drawn.text is None else drawn.text
        n_malformed += text is not None
        seqs.append(render(by_id[rec.demo_id], drawn.trace, "prior", data.types, reasoning_text=text,
                           action_format=cfg.data.action_format))
    if n_malformed:
        log.warning("bootstrap: %d of %d refined traces are not well formed and are trained as sampled text",
                    n_malformed, len(seqs))
    n_empty = sum(1 for q in seqs if not q.reasoning)
    if n_empty == len(seqs):
        log.warning("bootstrap: every refined trace is empty; the policy is trained without reasoning")
    return seqs, {"n_malformed": n_malformed, "n_empty": n_empty}


STAGES: dict[str, StageSpec] = {
    "warmstart": StageSpec("warmstart", "joint prior/posterior on the reasoning-dropout mixture",
                           _warmstart_sequences),
    "bootstrap": StageSpec("bootstrap", "fresh adapter on the refined traces", _bootstrap_sequences),
    "all": StageSpec("all", "baseline: all primitives", _all_sequences),
    "noreason": StageSpec("noreason", "baseline: no reasoning", _noreason_sequences),
    "all_noreason": StageSpec("all_noreason", "baseline: the all-primitives adapter post-trained without reasoning",
                              _noreason_sequences, parent="all"),
}


def stage_config(cfg: RecipeConfig, stage: str, base: Path, data: DataBundle, extra: dict[str, Any] | None = None
                 ) -> dict[str, Any]:
    """The resolved configuration recorded (and hashed) for a stage: the recipe, the base checkpoint's digest,
    the training data's digest and the stage's own inputs (``extra``). Output locations are not part of it."""
    return {"stage": stage, "base": checkpoint_digest(base), "data": data_digest(data),
            "recipe": recipe_sections(cfg, WARMSTART_SECTIONS if stage == "warmstart" else TRAIN_SECTIONS),
            **(extra or {})}


TRAIN_SECTIONS = ("seed", "data", "model", "train")
"""The config sections a training stage depends on (plus ``warmstart`` for the warm start); the others (refine,
predict, eval, closed loop, baselines, name) never change what a training stage produces."""
WARMSTART_SECTIONS = (*TRAIN_SECTIONS, "warmstart")
"""The config sections the warm start depends on (``pretrain`` reaches it only through the base checkpoint)."""
REFINE_SECTIONS = ("seed", "refine")


OPERATIONAL_FIELDS = {"train": ("gradient_checkpointing", "save_steps", "save_total_limit", "logging_steps",
                               "report_to"),
                     "refine": ("max_rows_per_pass",)}
"""Fields that change how a stage runs (memory, checkpoints, logs) but not what it produces: not in its identity."""


def recipe_sections(cfg: RecipeConfig, names: Sequence[str]) -> dict[str, Any]:
    """The named top-level parts of the recipe config (what a stage's identity is made of), without the
    :data:`OPERATIONAL_FIELDS`."""
    full = cfg.to_dict()
    out = {n: full[n] for n in names}
    for section, keys in OPERATIONAL_FIELDS.items():
        if section in out:
            out[section] = {k: v for k, v in out[section].items() if k not in keys}
    return out


def checkpoint_digest(path: Path) -> str:
    """A content digest of a checkpoint folder: the cached tiny base's stamp (its build spec), else the names,
    sizes and the config / tokenizer / index files of a real checkpoint (weights are not read: multi-GB)."""
    import hashlib

    path = Path(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.iterdir() if p.is_file()):
        h.update(f"{f.name}:{f.stat().st_size}".encode())
        if f.suffix in (".json", ".jinja", ".txt") and f.stat().st_size < 16 * 2 ** 20:
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def data_digest(data: DataBundle) -> str:
    """A content digest of the training demonstrations and primitive types."""
    return config_hash({"train": [d.to_dict() for d in data.train], "types": [t.to_dict() for t in data.types]})


def finished(run_dir: Path, resolved: dict[str, Any], *, overwrite: bool = False) -> Mapping[str, Any] | None:
    """The record of ``run_dir``'s completed stage when it was made from this exact identity (``resolved``), by the
    one cache rule (:func:`rbencore_nav.core.provenance.check_cache`); None when there is none to reuse.

    Raises:
        ValueError: ``run_dir`` holds a completed stage made with another config or other inputs (the message
            lists what differs), unless ``overwrite`` (then None: the stage runs again and replaces it).
    """
    check = check_cache(run_dir / STAGE_FILE, resolved)
    if check.valid:
        return check.record
    if check.stale and not overwrite:
        raise ValueError(f"{run_dir}: holds a finished {check.record.get('stage', '?')!r} stage made with another "
                         f"config or other inputs ({', '.join(check.changes()) or 'unknown'}); pass --overwrite to "
                         "replace it or use another --run-dir")
    if check.stale:
        log.info("%s: re-running: its config or inputs changed (%s)", run_dir, ", ".join(check.changes()))
    return None


def create_reasoner(cfg: RecipeConfig, base: Path, types: Sequence[PrimitiveType]) -> Any:
    """A fresh LoRA reasoner on ``base`` configured from ``cfg``."""
    from rbencore_nav.models.reasoner import Qwen3VLReasoner

    return Qwen3VLReasoner.create(base, primitive_types=types, domain=cfg.data.domain,
                                  action_format=cfg.data.action_format, lora_r=cfg.model.lora_r,
                                  lora_alpha=cfg.model.lora_alpha, max_new_tokens=cfg.predict.max_new_tokens,
                                  min_pixels=cfg.model.min_pixels, max_pixels=cfg.model.max_pixels, seed=cfg.seed,
                                  modules_to_save=("embed_tokens", "lm_head") if cfg.model.train_embeddings else ())


def continue_reasoner(parent: str | Path, base: Path) -> Any:
    """The trained reasoner of run ``parent``, loaded trainable on ``base`` to train further (a missing adapter is
    refused before, by :func:`adapter_digest` of the stage's identity)."""
    from rbencore_nav.models.reasoner import Qwen3VLReasoner

    return Qwen3VLReasoner.load(parent, base_path=base, trainable=True)


@contextmanager
def locked_run_folder(run_dir: Path) -> Iterator[None]:
    """Hold ``run_dir``'s lock (:func:`rbencore_nav.core.locks.folder_lock`): a second process on the same run
    folder is refused naming this one's PID. Under torchrun only rank 0 locks (the ranks of one launch share it)."""
    from rbencore_nav.encore.runner import dist_info

    if dist_info().rank != 0:
        yield
        return
    with folder_lock(run_dir, what="run folder"):
        yield


@contextmanager
def stage_log(run_dir: Path) -> Iterator[None]:
    """Copy this package's INFO-and-above log records into ``run_dir/log.txt`` while a stage runs."""
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / "log.txt", encoding="utf-8")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    pkg = logging.getLogger("rbencore_nav")
    old = pkg.level
    pkg.addHandler(handler)
    if pkg.getEffectiveLevel() > logging.INFO:
        pkg.setLevel(logging.INFO)
    try:
        yield
    finally:
        pkg.removeHandler(handler)
        handler.close()
        pkg.setLevel(old)


def run_train_stage(cfg: RecipeConfig, stage: str, run_dir: str | Path, data: DataBundle, base: Path, *,
                    refined: RefinedTraces | None = None, parent: str | Path | None = None, overwrite: bool = False,
                    callbacks: Sequence[Any] = ()) -> StageResult:
    """Train one stage of :data:`STAGES` into ``run_dir``.

    Args:
        cfg: The recipe config.
        stage: A name of :data:`STAGES`.
        run_dir: The stage's run folder.
        data: The recipe's demonstrations.
        base: The base checkpoint folder.
        refined: The refined traces of a refine run (stage ``bootstrap``: :attr:`RefineResult.refined`, or
            :meth:`RefinedTraces.read` of a ``refined.jsonl``).
        parent: The run directory of the stage this one continues (``all_noreason``: the ``all`` run).
        overwrite: Replace a finished run made with another config or other inputs (else refuse).
        callbacks: Extra HF ``TrainerCallback`` objects (e.g. a progress bar).

    Returns:
        The :class:`StageResult` (its record is ``run_dir/stage.json``; the log goes to ``run_dir/log.txt``).
    """
    with locked_run_folder(Path(run_dir)), stage_log(Path(run_dir)):
        return _run_train_stage(cfg, stage, Path(run_dir), data, base, refined, parent, overwrite, callbacks)


def _run_train_stage(cfg: RecipeConfig, stage: str, run_dir: Path, data: DataBundle, base: Path,
                     refined: RefinedTraces | None, parent: str | Path | None, overwrite: bool,
                     callbacks: Sequence[Any]) -> StageResult:
    if stage not in STAGES:
        raise KeyError(f"unknown stage {stage!r}; valid: {', '.join(STAGES)}")
    spec = STAGES[stage]
    if (spec.parent is None) != (parent is None):
        raise ValueError(f"stage {stage!r} " + (f"continues the {spec.parent!r} run: give its run directory "
                                                f"(--parent runs/{spec.parent})" if spec.parent else
                                                "starts from the base checkpoint; it takes no parent run"))
    extra = {"refined": None if refined is None else file_digest(refined.path),
             "parent": None if parent is None else adapter_digest(parent)}
    resolved = stage_config(cfg, stage, base, data, extra)
    done = finished(run_dir, resolved, overwrite=overwrite)
    if done is not None:
        log.info("stage %s already finished in %s with the same config and inputs; skipping", stage, run_dir)
        return StageResult(stage, run_dir, done, True)
    seqs, facts = spec.build(cfg, data, refined)
    if not seqs:
        raise ValueError(f"stage {stage!r}: no training sequences (no training demonstrations?)")
    from rbencore_nav.models.training import CheckpointPolicy

    reasoner = create_reasoner(cfg, base, data.types) if parent is None else continue_reasoner(parent, base)
    t = cfg.train
    steps = cfg.warmstart.steps if stage == "warmstart" and cfg.warmstart.steps > 0 else t.max_steps
    report = reasoner.train(seqs, output_dir=run_dir, epochs=t.epochs, lr=t.lr, batch_size=t.batch_size,
                            grad_accum=t.grad_accum, max_steps=steps, seed=cfg.seed,
                            time_budget_s=t.time_budget_s or None, group_by_length=t.group_by_length,
                            warmup_steps=t.warmup_steps, callbacks=callbacks, logging_steps=t.logging_steps,
                            gradient_checkpointing=t.gradient_checkpointing,
                            checkpoints=CheckpointPolicy(t.save_steps, t.save_total_limit, t.report_to,
                                                         identity=config_hash(resolved), discard_stale=overwrite))
    kinds: dict[str, int] = {}
    for s in seqs:
        kinds[s.kind] = kinds.get(s.kind, 0) + 1
    record = {"stage": stage, "n_sequences": len(seqs), "sequence_kinds": kinds, **facts,
              "train": report.to_dict(), "device": str(reasoner.device), "dtype": str(reasoner.dtype),
              **identity_record(resolved), "env": env_block(resolved)}
    atomic_write_json(run_dir / STAGE_FILE, record)
    return StageResult(stage, run_dir, record, False)


def refine_settings(cfg: RecipeConfig) -> RefineSettings:
    """The :class:`~rbencore_nav.encore.runner.RefineSettings` of ``cfg`` (``refine`` section and the seed)."""
    from rbencore_nav.encore.runner import RefineSettings

    r = cfg.refine
    return RefineSettings(k=r.k, seed=cfg.seed, temperature=r.temperature, batch_size=r.batch_size,
                          weighting=r.weighting, malformed=r.malformed)


def run_refine(cfg: RecipeConfig, warm_dir: str | Path, run_dir: str | Path, data: DataBundle, *,
               overwrite: bool = False) -> RefineResult:
    """Alg. 2 over the training demonstrations with the warmstarted model; shards by rank under torchrun.

    Writes ``refined.rank<r>-of-<w>.jsonl`` per rank (incremental, resumable), then rank 0 merges them into
    ``refined.jsonl`` (original demo order) and writes ``primitive_stats.json`` and ``stage.json``.

    Returns:
        The :class:`RefineResult` (on rank 0 with the refined traces in memory).
    """
    with locked_run_folder(Path(run_dir)), stage_log(Path(run_dir)):
        return _run_refine(cfg, warm_dir, Path(run_dir), data, overwrite)


def _run_refine(cfg: RecipeConfig, warm_dir: str | Path, run_dir: Path, data: DataBundle, overwrite: bool
                ) -> RefineResult:
    from rbencore_nav.encore.refine import RefineRecord
    from rbencore_nav.encore.runner import dist_info, merge_shards, refine_to_jsonl
    from rbencore_nav.models.reasoner import SAMPLER_VERSION, Qwen3VLReasoner

    done = finished(run_dir, refine_config(cfg, warm_dir, data), overwrite=overwrite)
    if done is not None:
        log.info("refine already finished in %s with the same config and inputs; skipping", run_dir)
        return RefineResult("refine", run_dir, done, True, RefinedTraces.read(run_dir / "refined.jsonl"))
    dist = dist_info()
    if overwrite and dist.rank == 0:
        for old in run_dir.glob("refined.rank*-of-*.jsonl"):
            if (run_dir / STAGE_FILE).is_file():  # a finished run with other inputs: its shards are stale
                old.unlink()
    reasoner = Qwen3VLReasoner.load(warm_dir, trainable=False)
    r = cfg.refine
    # the posterior's generation cap for refinement (propose takes the reasoner's default)
    reasoner.config = dataclasses.replace(reasoner.config, max_new_tokens=r.max_new_tokens,
                                          max_rows_per_pass=r.max_rows_per_pass)
    shard = run_dir / f"refined.rank{dist.rank}-of-{dist.world_size}.jsonl"
    extra = {"max_new_tokens": r.max_new_tokens, "warm_adapter": adapter_digest(warm_dir), "sampler": SAMPLER_VERSION}
    rep = refine_to_jsonl(list(data.train), reasoner, shard, refine_settings(cfg), dist=dist, run_extra=extra)
    _barrier(dist.world_size)
    if dist.rank != 0:
        return RefineResult("refine", run_dir, {"rank": dist.rank, "shard": rep.to_dict()}, False)
    shards = [run_dir / f"refined.rank{r}-of-{dist.world_size}.jsonl" for r in range(dist.world_size)]
    merged = merge_shards(shards, run_dir / "refined.jsonl", [d.id for d in data.train])
    refined = RefinedTraces(run_dir / "refined.jsonl",
                            tuple(RefineRecord.from_dict(d, ReasoningTrace.from_dict) for d in merged))
    record = _refine_summary(cfg, refined, warm_dir, data, reasoner, dist.world_size, rep.to_dict())
    return RefineResult("refine", run_dir, record, False, refined)


def adapter_digest(run_dir: str | Path) -> str:
    """SHA-256 (16 hex) of a run's saved adapter weights: the identity of a trained stage's output."""
    import hashlib

    adapter = Path(run_dir) / "adapter"
    files = sorted(adapter.glob("*.safetensors")) if adapter.is_dir() else []
    if not files:
        raise FileNotFoundError(f"{adapter}: no adapter weights (*.safetensors); train the stage first")
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _refine_summary(cfg: RecipeConfig, refined: RefinedTraces, warm_dir: str | Path, data: DataBundle,
                    reasoner: Any, world_size: int, shard: dict[str, Any]) -> dict[str, Any]:
    from rbencore_nav.encore.stats import primitive_stats

    run_dir = refined.path.parent
    stats = primitive_stats(list(refined.records), [t.name for t in data.types], length_fn=reasoner.count_tokens,
                            render_fn=lambda tr: tr.render(data.types))
    resolved = refine_config(cfg, warm_dir, data)
    if stats.degenerate:
        log.warning("refine: degenerate refinement (%d of %d drawn traces empty, ESS < 1.5 for %d demos): the "
                    "refined set carries no selection", stats.n_drawn_empty, stats.n_demos, stats.n_degenerate)
    if stats.n_well_formed < stats.n_candidates:
        log.debug("refine: %d of %d candidates well formed (%d hit the %d-token cap)", stats.n_well_formed,
                 stats.n_candidates, stats.n_hit_cap, cfg.refine.max_new_tokens)
    out = {"stage": "refine", "n_demos": len(refined.records), "k": cfg.refine.k,
           "temperature": cfg.refine.temperature, "weighting": cfg.refine.weighting,
           "malformed": cfg.refine.malformed, "world_size": world_size, "warmstart_rate": 1.0 - cfg.warmstart.d,
           "primitive_stats": stats.to_dict(), "shard": shard, **identity_record(resolved),
           "env": env_block(resolved)}
    atomic_write_json(run_dir / "primitive_stats.json", stats.to_dict())
    atomic_write_json(run_dir / STAGE_FILE, out)
    return out


def refine_config(cfg: RecipeConfig, warm_dir: str | Path, data: DataBundle) -> dict[str, Any]:
    """The resolved configuration recorded (and hashed) for a refine stage: the recipe, the warm adapter's digest,
    the training data's digest (not the folder names) and the versions of the sampler and of the refine record
    format (a refine folder made by another sampler is never reused)."""
    from rbencore_nav.encore.runner import REFINE_FORMAT_VERSION
    from rbencore_nav.models.reasoner import SAMPLER_VERSION

    return {"stage": "refine", "warm_adapter": adapter_digest(warm_dir), "data": data_digest(data),
            "recipe": recipe_sections(cfg, REFINE_SECTIONS), "sampler": SAMPLER_VERSION,
            "format": REFINE_FORMAT_VERSION}


def _barrier(world_size: int) -> None:
    """Synchronise ranks (gloo on CPU, nccl on GPU) when running under torchrun/accelerate."""
    if world_size <= 1:
        return
    import torch
    import torch.distributed as tdist

    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    tdist.barrier()

