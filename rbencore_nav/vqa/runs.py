"""VQA generation of navigation reasoning primitives (paper App. D, "Self-Generated Reasoning Primitives").

For each (sample, embodiment) a VLM sees the scene image with the ground-truth path drawn on it and the legged
prompt (:func:`build_vqa_prompt`), and answers one XML block per primitive; :func:`parse_vqa_response` pulls
the texts out robustly. Backends sit behind :class:`VQABackend` and are registered by name:

* ``transformers``: a local VLM folder (``AutoModelForImageTextToText`` + ``AutoProcessor``, never downloads);
* ``openai``: an OpenAI-compatible ``/chat/completions`` endpoint (``httpx2``, redirects refused);
* ``precomputed``: responses from a JSONL file ``{"sample_id", "embodiment", "text"}``.

:func:`run_vqa` caches each answer on disk (one JSON file per key, written atomically), so a rerun resumes
and a finished run calls the backend zero times.

Example:
    >>> backend = make_vqa_backend("precomputed", responses="responses.jsonl")  # doctest: +SKIP
    >>> report = run_vqa(iter_navitrace("navitrace/"), backend, NAVIGATION_PRIMITIVES, "cache/")  # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import atomic_write_json
from rbencore_nav.core.records import PrimitiveType
from rbencore_nav.core.redact import redact
from rbencore_nav.vqa.backends import (
    VQABackend,
    VQABatchError,
    VQARequest,
)
from rbencore_nav.vqa.parse import VQAParse, parse_vqa_response
from rbencore_nav.vqa.prompt import (
    OVERLAY_VERSION,
    build_vqa_prompt,
    draw_path_overlay,
    xml_types,
)

logger = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------------- runner


@dataclass(frozen=True)
class VQAResult:
    """The answer for one (sample, embodiment), parsed."""

    sample_id: str
    embodiment: str
    text: str
    parse: VQAParse
    cached: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable result (response text, parse, cache flag)."""
        return {"sample_id": self.sample_id, "embodiment": self.embodiment, "text": self.text,
                "parse": self.parse.to_dict(), "cached": self.cached}


@dataclass(frozen=True)
class VQAReport:
    """Outcome of :func:`run_vqa`.

    Attributes:
        backend: The backend fingerprint.
        primitives: Primitive names, in order.
        results: One :class:`VQAResult` per answered key, in input order.
        failures: ``((sample_id, embodiment, error), ...)`` for keys the backend could not answer.
        n_backend_calls: ``backend.generate`` calls made (0 on a fully cached rerun).
    """

    backend: str
    primitives: tuple[str, ...]
    results: tuple[VQAResult, ...]
    failures: tuple[tuple[str, str, str], ...] = ()
    n_backend_calls: int = 0

    def primitives_by_key(self) -> dict[tuple[str, str], dict[str, str]]:
        """``{(sample_id, embodiment): {primitive name: text}}`` for :func:`navitrace_demos`."""
        return {(r.sample_id, r.embodiment): dict(r.parse.texts) for r in self.results}

    def per_primitive(self) -> dict[str, dict[str, int]]:
        """Counts per primitive over the answered keys: present, missing, empty, repeated, unclosed."""
        out = {n: {"present": 0, "missing": 0, "empty": 0, "repeated": 0, "unclosed": 0} for n in self.primitives}
        for r in self.results:
            for n in self.primitives:
                c = out[n]
                c["present" if n in r.parse.texts else "missing"] += 1
                c["empty"] += n in r.parse.empty
                c["repeated"] += n in r.parse.repeated
                c["unclosed"] += n in r.parse.unclosed
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable report; only results with parse problems are listed individually."""
        issues = [{"sample_id": r.sample_id, "embodiment": r.embodiment,
                   **{k: v for k, v in r.parse.to_dict().items() if k != "texts" and v}}
                  for r in self.results if not r.parse.ok or r.parse.extra_tags]
        return {"backend": self.backend, "n_keys": len(self.results) + len(self.failures),
                "n_answered": len(self.results), "n_cached": sum(r.cached for r in self.results),
                "n_failed": len(self.failures), "n_backend_calls": self.n_backend_calls,
                "n_fully_parsed": sum(r.parse.ok for r in self.results), "per_primitive": self.per_primitive(),
                "issues": issues, "failures": [{"sample_id": s, "embodiment": e, "error": m}
                                               for s, e, m in self.failures]}


def _prompt_hash(prompt: str) -> str:
    return hashlib.sha256(prompt.encode("utf-8")).hexdigest()[:16]


def vqa_cache_path(cache_dir: str | Path, sample_id: str, embodiment: str, prompt: str, fingerprint: str) -> Path:
    """The cache file of one key: readable prefix + hash of (sample, embodiment, prompt, backend, overlay)."""
    blob = json.dumps([sample_id, embodiment, _prompt_hash(prompt), fingerprint, OVERLAY_VERSION])
    digest = hashlib.sha256(blob.encode("utf-8")).hexdigest()[:24]
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", f"{sample_id}__{embodiment}")[:80]
    return Path(cache_dir) / f"{safe}__{digest}.json"


def _read_cache(path: Path, sample_id: str, embodiment: str, prompt: str) -> str | None:
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"VQA cache file {path} is unreadable ({type(exc).__name__}); delete it to regenerate"
                         ) from None
    if (rec.get("sample_id"), rec.get("embodiment"), rec.get("prompt_hash")) != (
            sample_id, embodiment, _prompt_hash(prompt)) or not isinstance(rec.get("text"), str):
        raise ValueError(f"VQA cache file {path} does not match key ({sample_id!r}, {embodiment!r})")
    return rec["text"]


@dataclass
class _Pending:
    key: tuple[str, str]
    prompt: str
    path: Path
    sample: Any
    trace_px: np.ndarray


def _vqa_keys(samples: Iterable[Any], types: Sequence[PrimitiveType]) -> Iterable[tuple[Any, str, str, np.ndarray]]:
    for s in samples:
        for emb in s.embodiments:
            trace = s.gt_traces(emb)[0]
            norm = trace / np.array([float(s.width), float(s.height)])
            yield s, emb, build_vqa_prompt(s.task, emb, norm, types), trace


def _flush(batch: list[_Pending], backend: VQABackend, fingerprint: str,
           answers: dict[tuple[str, str], str], failures: dict[tuple[str, str], str]) -> None:
    """Ask the backend for ``batch``; cache answers, record failures (never raises for backend errors)."""
    requests = [VQARequest(p.key, p.prompt, draw_path_overlay(p.sample.load_image(), p.trace_px)) for p in batch]
    try:
        texts = backend.generate(requests)
        if len(texts) != len(requests):
            raise RuntimeError(f"backend returned {len(texts)} answers for {len(requests)} requests")
        got, errors = dict(enumerate(texts)), {}
    except VQABatchError as exc:
        got, errors = exc.results, exc.errors
    except Exception as exc:  # noqa: BLE001 - outermost per-batch isolation; every key is reported
        got, errors = {}, {i: f"{type(exc).__name__}: {exc}" for i in range(len(batch))}
    errors = {i: redact(e) for i, e in errors.items()}
    for i, p in enumerate(batch):
        if i in got:
            atomic_write_json(p.path, {"sample_id": p.key[0], "embodiment": p.key[1],
                                       "prompt_hash": _prompt_hash(p.prompt), "backend": fingerprint,
                                       "overlay": OVERLAY_VERSION, "text": str(got[i])})
            answers[p.key] = str(got[i])
        else:
            failures[p.key] = errors.get(i, "no answer")
            logger.warning("VQA failed for %s: %s", p.key, failures[p.key])


def run_vqa(samples: Iterable[Any], backend: VQABackend, primitive_types: Sequence[PrimitiveType],
            cache_dir: str | Path, *, batch_size: int = 8) -> VQAReport:
    """Generate (or load from cache) and parse one VQA answer per (sample, embodiment).

    Samples are streamed: only the current batch's samples are held, so real-size masks never pile up.

    Args:
        samples: NaviTrace samples with ground truth (anything with the :class:`NaviTraceSample` fields).
        backend: The answering backend.
        primitive_types: xml-style primitives asked for and parsed.
        cache_dir: Folder of per-key JSON answers (created); existing answers are reused.
        batch_size: Requests per ``backend.generate`` call.

    Returns:
        The :class:`VQAReport`; backend failures are listed in it, not raised.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    types = xml_types(primitive_types)
    fingerprint = backend.fingerprint
    order: list[tuple[tuple[str, str], str, bool]] = []
    answers: dict[tuple[str, str], str] = {}
    failures: dict[tuple[str, str], str] = {}
    batch: list[_Pending] = []
    seen: set[tuple[str, str]] = set()
    calls = 0
    for s, emb, prompt, trace in _vqa_keys(samples, types):
        key = (s.sample_id, emb)
        if key in seen:
            raise ValueError(f"duplicate VQA key {key} (sample ids must be unique)")
        seen.add(key)
        path = vqa_cache_path(cache_dir, s.sample_id, emb, prompt, fingerprint)
        cached = _read_cache(path, s.sample_id, emb, prompt)
        order.append((key, prompt, cached is not None))
        if cached is not None:
            answers[key] = cached
            continue
        batch.append(_Pending(key, prompt, path, s, trace))
        if len(batch) >= batch_size:
            _flush(batch, backend, fingerprint, answers, failures)
            calls, batch = calls + 1, []
    if batch:
        _flush(batch, backend, fingerprint, answers, failures)
        calls += 1
    results = tuple(VQAResult(k[0], k[1], answers[k], parse_vqa_response(answers[k], types), c)
                    for k, _, c in order if k in answers)
    fails = tuple((k[0], k[1], failures[k]) for k, _, _ in order if k in failures)
    return VQAReport(backend=fingerprint, primitives=tuple(t.name for t in types), results=results,
                     failures=fails, n_backend_calls=calls)
