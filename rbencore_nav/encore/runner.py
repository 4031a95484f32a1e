"""Resumable, sharded refinement runs writing one JSON line per demonstration.

Sharding: the demonstrations are sorted by ``id`` (string order) and cut into chunks of ``batch_size``; chunk i
belongs to rank ``i % world_size`` and is proposed in one ``propose`` call. The chunks do not depend on the input
order or on ``world_size``, so merging the shards of any ``world_size`` gives the same refined set (a batched
sampler may depend on the composition of its batch, which this fixes).

File format: each line is ``RefineRecord.to_dict(trace_to_dict)`` plus ``"run"`` (:meth:`RefineSettings.identity`:
seed, K, temperature, batch size, weighting, malformed policy and :data:`REFINE_FORMAT_VERSION`; plus the caller's
``run_extra``, e.g. the generation cap and the hash of the model). Lines are appended whole and flushed + fsynced every ``flush_every`` records. On restart the
existing file is read: a partial last line (no trailing newline, e.g. after a kill) is truncated away, a chunk
whose records are all present is skipped, a partly written chunk is proposed again and only its missing records
are appended (the others come out identical), and a line from another run configuration or shard is an error.
Usage under ``torchrun --nproc-per-node 2 ...`` or ``accelerate launch``::

    info = dist_info()
    report = refine_to_jsonl(demos, model, f"refined.rank{info.rank}.jsonl", RefineSettings(k=8, seed=0), dist=info)
    # after all ranks finished, on one process:
    merge_shards([f"refined.rank{r}.jsonl" for r in range(info.world_size)], "refined.jsonl",
                 [d.id for d in demos])
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav.core.locks import folder_lock
from rbencore_nav.core.progress import progress_bar
from rbencore_nav.core.records import jsonl_line, write_jsonl
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.encore.refine import RefineRecord, refine

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    """Process placement read from the launcher's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"rank": self.rank, "world_size": self.world_size, "local_rank": self.local_rank}


def _env_int(env: Mapping[str, str], name: str, default: int) -> int:
    raw = env.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None


def dist_info(environ: Mapping[str, str] | None = None) -> DistInfo:
    """Rank / world size / local rank as set by torchrun or accelerate; a single process when none are set.

    Args:
        environ: Mapping to read (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    if ("RANK" in env) != ("WORLD_SIZE" in env):
        raise ValueError("RANK and WORLD_SIZE must be set together (got only one of them)")
    info = DistInfo(_env_int(env, "RANK", 0), _env_int(env, "WORLD_SIZE", 1), _env_int(env, "LOCAL_RANK", 0))
    _check_rank(info.rank, info.world_size)
    return info


def _check_rank(rank: int, world_size: int) -> None:
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}")


def shard_chunks(demos: Iterable[Any], rank: int, world_size: int, chunk_size: int = 1) -> list[list[Any]]:
    """This rank's chunks: the demonstrations sorted by ``id``, cut into ``chunk_size`` chunks, every
    ``world_size``-th chunk from ``rank``.

    Raises:
        ValueError: On a bad rank / world size / chunk size or duplicate demonstration ids.
    """
    _check_rank(rank, world_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    ordered = sorted(demos, key=lambda d: d.id)
    dups = sorted({a.id for a, b in zip(ordered, ordered[1:], strict=False) if a.id == b.id})
    if dups:
        raise ValueError(f"duplicate demonstration ids: {dups[:5]}{' ...' if len(dups) > 5 else ''}")
    chunks = [ordered[i:i + chunk_size] for i in range(0, len(ordered), chunk_size)]
    return chunks[rank::world_size]


def shard_for_rank(demos: Iterable[Any], rank: int, world_size: int, chunk_size: int = 1) -> list[Any]:
    """This rank's demonstrations (the concatenation of :func:`shard_chunks`)."""
    return [d for chunk in shard_chunks(demos, rank, world_size, chunk_size) for d in chunk]


@dataclass(frozen=True)
class RefineRunReport:
    """What :func:`refine_to_jsonl` did.

    Attributes:
        out_path: The JSONL file.
        rank: This process's rank.
        world_size: Number of shards.
        n_shard: Demonstrations in this rank's shard.
        n_resumed: Records already in the file at start (skipped).
        n_written: Records written by this call.
        truncated_bytes: Bytes of a partial last line removed at start (0 when none).
        run: The run identity of its lines (:meth:`RefineSettings.identity` plus the caller's ``run_extra``).
    """

    out_path: str
    rank: int
    world_size: int
    n_shard: int
    n_resumed: int
    n_written: int
    truncated_bytes: int
    run: Mapping[str, Any]

    @property
    def complete(self) -> bool:
        return self.n_resumed + self.n_written == self.n_shard

    def to_dict(self) -> dict[str, Any]:
        return {"out_path": self.out_path, "rank": self.rank, "world_size": self.world_size,
                "n_shard": self.n_shard, "n_resumed": self.n_resumed, "n_written": self.n_written,
                "truncated_bytes": self.truncated_bytes, "run": dict(self.run), "complete": self.complete}


def _truncate_partial_tail(path: Path) -> int:
    """Cut everything after the last newline; returns the number of bytes removed."""
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        pos, chunk = size, 1 << 16
        while pos > 0:
            start = max(0, pos - chunk)
            fh.seek(start)
            nl = fh.read(pos - start).rfind(b"\n")
            if nl >= 0:
                keep = start + nl + 1
                break
            pos = start
        else:
            keep = 0
        if keep < size:
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())
    return size - keep


def _scan_existing(path: Path, run: Mapping[str, Any], shard_ids: set[str]) -> tuple[set[str], int]:
    """Done demo ids of an existing output file (after truncating a partial last line)."""
    if not path.exists():
        return set(), 0
    truncated = _truncate_partial_tail(path)
    if truncated:
        log.warning("%s: removed a partial last line (%d bytes) left by an interrupted run", path, truncated)
    done: set[str] = set()
    for lineno, d in iter_jsonl(path):
        rid = d.get("demo_id")
        if d.get("run") != dict(run):
            raise ValueError(f"{path}:{lineno}: record {rid!r} comes from run {d.get('run')}, not {dict(run)}; "
                             "use another output file or delete this one")
        if rid not in shard_ids:
            raise ValueError(f"{path}:{lineno}: demo {rid!r} is not in this rank's shard (wrong rank/world_size "
                             "or demo set?)")
        if rid in done:
            raise ValueError(f"{path}:{lineno}: demo {rid!r} appears twice")
        done.add(rid)
    return done, truncated


REFINE_FORMAT_VERSION = 2
"""Version of the refine record format and of the SIR draw that fills it, part of every line's ``run`` identity: a
shard written by another version is never resumed (bump it when the same run settings would write other records)."""


@dataclass(frozen=True)
class RefineSettings:
    """The settings of one refinement run (what :func:`refine_to_jsonl` records as each line's run identity).

    Attributes:
        k: Candidates per demonstration.
        seed: Run seed (see :func:`~rbencore_nav.encore.refine.refine`).
        temperature: Sampling temperature.
        batch_size: Demonstrations per chunk (one ``propose`` call; module docstring).
        weighting, malformed: Passed to :func:`~rbencore_nav.encore.refine.refine`.
        flush_every: Flush + fsync after this many records (and always at the end); not part of the identity.
    """

    k: int
    seed: int
    temperature: float = 1.0
    batch_size: int = 16
    weighting: str = "joint"
    malformed: str = "keep"
    flush_every: int = 1

    def identity(self) -> dict[str, Any]:
        """The run identity of the records: every field but ``flush_every``, plus :data:`REFINE_FORMAT_VERSION`."""
        return {"seed": int(self.seed), "k": int(self.k), "temperature": float(self.temperature),
                "batch_size": int(self.batch_size), "weighting": self.weighting, "malformed": self.malformed,
                "format": REFINE_FORMAT_VERSION}


def refine_to_jsonl(demos: Iterable[Any], model: Any, out_path: str | Path, settings: RefineSettings, *,
                    dist: DistInfo | None = None, trace_to_dict: Callable[[Any], Any] | None = None,
                    run_extra: Mapping[str, Any] | None = None, on_record: Callable[[Any], None] | None = None
                    ) -> RefineRunReport:
    """Refine this rank's shard into ``out_path`` (JSON lines), resuming a previous interrupted run.

    Args:
        demos: All demonstrations (every rank passes the same set); objects with a unique ``.id``.
        model: A :class:`~rbencore_nav.encore.protocol.ReasoningModel`.
        out_path: This rank's output file (appended to; created with its folder when absent).
        settings: The run's :class:`RefineSettings`.
        dist: This process's shard (``rank`` of ``world_size``; default: a single process).
        trace_to_dict: Trace serialiser (default ``trace.to_dict()``).
        run_extra: More run identity recorded in every line and checked on resume (e.g. the generation cap,
            the model's hash).
        on_record: Called with each record as it is written (progress, live statistics).

    Returns:
        A :class:`RefineRunReport`.

    Raises:
        FolderBusyError: Another process is writing this shard (its lock ``.<shard name>.lock`` names the PID).
    """
    dist = dist or DistInfo()
    if settings.flush_every < 1:
        raise ValueError(f"flush_every must be >= 1, got {settings.flush_every!r}")
    chunks = shard_chunks(demos, dist.rank, dist.world_size, settings.batch_size)
    shard_ids = {d.id for c in chunks for d in c}
    run = {**settings.identity(), **dict(run_extra or {})}
    path = Path(out_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with folder_lock(path.parent, what=f"refine shard {path.name} in", name=f".{path.name}.lock"):
        return _refine_locked(_Shard(chunks, shard_ids, run, path, dist), model, settings, trace_to_dict, on_record)


@dataclass(frozen=True)
class _Shard:
    """One rank's part of a refinement run: its chunks, their ids, the run identity, the file and the placement."""

    chunks: list[list[Any]]
    ids: set[str]
    run: dict[str, Any]
    path: Path
    dist: DistInfo


def _refine_locked(shard: _Shard, model: Any, settings: RefineSettings, trace_to_dict: Callable[[Any], Any] | None,
                   on_record: Callable[[Any], None] | None) -> RefineRunReport:
    """:func:`refine_to_jsonl` once its shard is locked: resume, refine the missing chunks, append."""
    path, run, rank, world_size = shard.path, shard.run, shard.dist.rank, shard.dist.world_size
    done, truncated = _scan_existing(path, run, shard.ids)
    todo = [c for c in shard.chunks if not all(d.id in done for d in c)]
    n_todo = sum(1 for c in todo for d in c if d.id not in done)
    log.log(logging.INFO if world_size > 1 or done else logging.DEBUG,  # a plain single-process run: no line
            "rank %d/%d: %d demos in shard, %d already done, %d to refine -> %s", rank, world_size, len(shard.ids),
            len(done), n_todo, path)
    written = 0
    with open(path, "a", encoding="utf-8") as fh:
        bar = progress_bar(n_todo, desc=f"refine rank {rank} (K={settings.k})", unit="demo")
        for chunk in todo:
            records = refine(chunk, model, settings.k, seed=settings.seed, temperature=settings.temperature,
                             batch_size=len(chunk), weighting=settings.weighting, malformed=settings.malformed)
            for rec in records:
                if rec.demo_id in done:
                    continue
                fh.write(jsonl_line({**rec.to_dict(trace_to_dict), "run": run}, allow_nan=False))
                written += 1
                bar.update(1)
                if on_record is not None:
                    on_record(rec)
                if written % settings.flush_every == 0:
                    fh.flush()
                    os.fsync(fh.fileno())
        bar.close()
        fh.flush()
        os.fsync(fh.fileno())
    return RefineRunReport(str(path), rank, world_size, len(shard.ids), len(done), written, truncated, run)


def merge_shards(shard_paths: Sequence[str | Path], out_path: str | Path, expected_ids: Sequence[str], *,
                 allow_missing: bool = False) -> list[dict[str, Any]]:
    """Merge shard files into ``out_path`` in the order of ``expected_ids`` (the original demo order).

    Raises:
        ValueError: On a demo id in two lines or shards, an id not in ``expected_ids``, shards from different
            run configurations, or (unless ``allow_missing``) expected ids absent from every shard.

    Returns:
        The merged record dicts, in ``expected_ids`` order (missing ids are logged and left out).
    """
    if len(set(expected_ids)) != len(expected_ids):
        raise ValueError("expected_ids contains duplicates")
    expected = set(expected_ids)
    found: dict[str, tuple[dict[str, Any], str]] = {}
    runs: set[str] = set()
    for sp in shard_paths:
        for lineno, d in iter_jsonl(sp):
            rid = d.get("demo_id")
            where = f"{sp}:{lineno}"
            if rid in found:
                raise ValueError(f"{where}: demo {rid!r} duplicated (also at {found[rid][1]})")
            if rid not in expected:
                raise ValueError(f"{where}: demo {rid!r} is not among the expected ids")
            runs.add(json.dumps(d.get("run"), sort_keys=True))
            found[rid] = (d, where)
    if len(runs) > 1:
        raise ValueError(f"shards come from different run configurations: {sorted(runs)}")
    missing = [i for i in expected_ids if i not in found]
    if missing:
        msg = f"{len(missing)} of {len(expected_ids)} demos missing from the shards, e.g. {missing[:5]}"
        if not allow_missing:
            raise ValueError(msg)
        log.warning(msg)
    merged = [found[i][0] for i in expected_ids if i in found]
    write_jsonl(out_path, merged)
    return merged


def read_refined(path: str | Path, trace_from_dict: Callable[[Any], Any]) -> list[RefineRecord]:
    """Read a refine JSONL file (a shard or a merged file) back into :class:`RefineRecord` objects."""
    out = []
    for lineno, d in iter_jsonl(path):
        try:
            out.append(RefineRecord.from_dict(d, trace_from_dict))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}:{lineno}: {exc}") from None
    return out
