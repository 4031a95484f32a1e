"""Prediction loading: planning predictions, their alignment to the GT tokens, and NaviTrace predictions.

Planning formats: a JSON object ``{token: [[x, y] * 6]}`` (metres, x right, y forward), a reference pickle dict
(only with ``allow_pickle``), or JSON lines ``{"token", "trajectory", "parse_failed"?, "error"?}`` (what
``rbencore-nav predict`` writes). In JSON lines a row with ``"parse_failed": true`` is a **fallback**: with a
trajectory (the stationary plan the paper substitutes for an answer that did not parse) it is scored and counted
in ``n_fallback``; with ``"trajectory": null`` it is unscorable (``n_invalid``). Every result prints both counts.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.numbers import NAVITRACE_LIMIT, PLANNING_LIMIT_M, out_of_range, real_array
from rbencore_nav.core.strict_json import iter_jsonl, load_json
from rbencore_nav.evaluation.gt_bundle import HORIZON, PlanningGT
from rbencore_nav.evaluation.reference_files import read_pickle

logger = logging.getLogger(__name__)

TRAJ_SUFFIX = "_trajectory"


# --------------------------------------------------------------------------------------------- predictions


@dataclass(frozen=True)
class PlanningPredictions:
    """Planning predictions from one file.

    Attributes:
        trajectories: token -> (6, 2) float64 metres, metric frame (valid rows only).
        invalid: token -> reason, for rows that cannot be scored (null, non-finite, out of range).
        fallback: Tokens whose trajectory is a fallback (the model's answer did not parse), scored but counted.
        path: Source file.
        fmt: ``"json"``, ``"jsonl"`` or ``"pickle"``.
        notes: Record of what was normalised (e.g. stripped ``_trajectory`` suffixes).
    """

    trajectories: Mapping[str, np.ndarray]
    invalid: Mapping[str, str] = field(default_factory=dict)
    fallback: frozenset[str] = frozenset()
    path: str = ""
    fmt: str = "json"
    notes: tuple[str, ...] = ()

    @property
    def tokens(self) -> set[str]:
        """Every token with a row in the file (scorable or not)."""
        return set(self.trajectories) | set(self.invalid)


def _pred_array(value: Any, where: str) -> tuple[np.ndarray | None, str | None]:
    """A (6, 2) trajectory, or ``(None, reason)`` for an unscorable row; a malformed value raises naming ``where``."""
    if value is None:
        return None, "no trajectory (null)"
    try:
        arr = real_array(value)
    except ValueError as exc:
        raise ValueError(f"{where}: field 'trajectory': {exc}") from None
    if arr.size != 2 * HORIZON or arr.shape[-1:] != (2,) and arr.ndim > 1:
        raise ValueError(f"{where}: field 'trajectory' must be 6 (x, y) waypoints (12 numbers), got shape "
                         f"{arr.shape}")
    arr = arr.reshape(HORIZON, 2)
    if not np.isfinite(arr).all():
        return None, "non-finite waypoint"
    if out_of_range(arr, PLANNING_LIMIT_M):
        return None, f"waypoint out of range (|x| or |y| > {PLANNING_LIMIT_M:g} m)"
    return arr, None


def load_planning_predictions(path: str | Path, *, allow_pickle: bool = False) -> PlanningPredictions:
    """Load planning predictions (JSON dict, reference pickle dict, or our ``predict`` JSONL).

    Args:
        path: ``.json`` / ``.jsonl`` / ``.pkl`` (``.pickle``) file.
        allow_pickle: Required for pickles.

    Returns:
        :class:`PlanningPredictions`. Unscorable rows (null, non-finite, beyond
        :data:`~rbencore_nav.core.numbers.PLANNING_LIMIT_M`, ``parse_failed``) are ``invalid`` with a reason.

    Raises:
        ValueError: Malformed file or value, naming the file, the line (JSONL), the token and the field:
            duplicate keys or tokens, strings / booleans as coordinates, a wrong number of waypoints.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: prediction file not found")
    suffix = p.suffix.lower()
    if suffix == ".jsonl":
        return _load_pred_jsonl(p)
    if suffix == ".json":
        obj = load_json(p)
        fmt = "json"
    elif suffix in (".pkl", ".pickle"):
        obj, fmt = read_pickle(p, allow_pickle), "pickle"
    else:
        raise ValueError(f"{p}: unknown prediction format {suffix!r}; use .json, .jsonl or .pkl")
    if not isinstance(obj, Mapping):
        raise ValueError(f"{p}: expected an object token -> [[x, y] * 6], got {type(obj).__name__}")
    return _from_mapping(p, obj, fmt)


def planning_predictions_from(value: Any, tokens: Sequence[str], where: str) -> PlanningPredictions:
    """Planning predictions given in memory: ``{token: (6, 2) array-like}`` or an ``(N, 6, 2)`` array whose rows
    follow ``tokens`` (the GT order).

    Args:
        value: The mapping or the array (metres, the GT's frame; validated like a file's rows).
        tokens: The GT tokens (the row order of an array).
        where: What to call the predictions in messages and ``PlanningPredictions.path``.

    Raises:
        ValueError: Wrong shape or row count, a non-string token, strings / booleans as coordinates.
        TypeError: ``value`` is neither a mapping nor an array.
    """
    if isinstance(value, Mapping):
        return _from_mapping(where, value, "arrays")
    if not isinstance(value, (np.ndarray, list, tuple)):
        raise TypeError(f"{where}: planning predictions must be a path, a {{token: array}} dict or an (N, 6, 2) "
                        f"array, got {type(value).__name__}")
    arr = real_array(value)
    if arr.ndim != 3 or arr.shape[0] != len(tokens):
        raise ValueError(f"{where}: an array of predictions must be (N, {HORIZON}, 2) with N = {len(tokens)} GT "
                         f"tokens in GT order, got shape {arr.shape}")
    return _from_mapping(where, dict(zip(tokens, arr, strict=True)), "arrays")


def navitrace_predictions_from(value: Mapping[Any, Any], where: str) -> dict[tuple[str, str], NaviTracePrediction]:
    """NaviTrace predictions given in memory: ``{(sample_id, embodiment): (n, 2) trace}`` in normalised image
    coordinates (x = col / W, y = row / H), as the JSONL ``trace`` field; None or a malformed trace is an invalid
    row with a reason.

    Raises:
        ValueError: A key that is not a (sample_id, embodiment) pair of strings with a known embodiment.
    """
    from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS

    out: dict[tuple[str, str], NaviTracePrediction] = {}
    for key, trace in value.items():
        if not (isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, str) for k in key)):
            raise ValueError(f"{where}: keys must be (sample_id, embodiment) string pairs, got {key!r}")
        if key[1] not in EMBODIMENTS:
            raise ValueError(f"{where}: sample {key[0]!r}: embodiment must be one of {list(EMBODIMENTS)}, "
                             f"got {key[1]!r}")
        arr, error = (None, "no trace") if trace is None else _nav_trace(trace)
        out[key] = NaviTracePrediction(key[0], key[1], arr, None, error)
    return out


def _from_mapping(p: str | Path, obj: Mapping[Any, Any], fmt: str) -> PlanningPredictions:
    bad = [k for k in obj if not isinstance(k, str) or not k]
    if bad:
        raise ValueError(f"{p}: keys must be non-empty token strings, got {bad[0]!r}")
    keys = list(obj)
    notes: list[str] = []
    strip = bool(keys) and all(k.endswith(TRAJ_SUFFIX) for k in keys)
    if strip:
        notes.append(f"stripped the {TRAJ_SUFFIX!r} suffix from {len(keys)} keys (OpenDriveVLA layout)")
    trajs: dict[str, np.ndarray] = {}
    invalid: dict[str, str] = {}
    for key, value in obj.items():
        tok = key[: -len(TRAJ_SUFFIX)] if strip else key
        arr, reason = _pred_array(value, f"{p}: token {tok!r}")
        if arr is None:
            invalid[tok] = str(reason)
        else:
            trajs[tok] = arr
    return PlanningPredictions(trajs, invalid, frozenset(), str(p), fmt, tuple(notes))


def _jsonl_token(row: Mapping[str, Any], where: str) -> str:
    name = "token" if "token" in row else "sample_id"
    tok = row.get(name)
    if not isinstance(tok, str) or not tok:
        raise ValueError(f"{where}: field 'token' (or 'sample_id') must be a non-empty string, got {tok!r}")
    return tok


def _load_pred_jsonl(p: Path) -> PlanningPredictions:
    trajs: dict[str, np.ndarray] = {}
    invalid: dict[str, str] = {}
    fallback: set[str] = set()
    for lineno, row in iter_jsonl(p):
        where = f"{p}:{lineno}"
        tok = _jsonl_token(row, where)
        if tok in trajs or tok in invalid:
            raise ValueError(f"{where}: row {lineno}: duplicate token {tok!r}")
        failed = row.get("parse_failed")
        if failed is not None and not isinstance(failed, bool):
            raise ValueError(f"{where}: token {tok!r}: field 'parse_failed' must be true/false, got {failed!r}")
        if failed and row.get("trajectory") is None:
            invalid[tok] = "parse_failed" + (f": {row['error']}" if row.get("error") else "")
            continue
        if "trajectory" not in row:
            raise ValueError(f"{where}: token {tok!r}: field 'trajectory' is missing (null marks an invalid row)")
        arr, reason = _pred_array(row["trajectory"], f"{where}: token {tok!r}")
        if arr is None:
            invalid[tok] = str(reason)
        else:
            trajs[tok] = arr
            if failed:
                fallback.add(tok)
    return PlanningPredictions(trajs, invalid, frozenset(fallback), str(p), "jsonl")


@dataclass(frozen=True)
class PlanningAlignment:
    """Predictions matched to GT tokens.

    Attributes:
        index: (M,) int indices into the GT of the scored tokens (GT order).
        pred: (M, 6, 2) float64 predictions of those tokens.
        missing: GT tokens with no prediction row (only non-empty with ``allow_missing``).
        invalid: GT token -> reason for rows present but unscorable.
        extra: Predicted tokens absent from the GT (ignored).
    """

    index: np.ndarray
    pred: np.ndarray
    missing: tuple[str, ...]
    invalid: Mapping[str, str]
    extra: tuple[str, ...]


def align_planning(gt: PlanningGT, preds: PlanningPredictions, *, allow_missing: bool = False,
                   exclude_fallback: bool = False) -> PlanningAlignment:
    """Match predictions to the GT token set (see the module docstring for the rules); with ``exclude_fallback``
    fallback rows are unscorable (``invalid``, reason ``fallback excluded``) instead of scored."""
    if exclude_fallback and preds.fallback:
        kept = {t: a for t, a in preds.trajectories.items() if t not in preds.fallback}
        excluded = {t: "fallback excluded (the answer did not parse)" for t in preds.fallback}
        preds = PlanningPredictions(kept, {**preds.invalid, **excluded}, frozenset(), preds.path, preds.fmt,
                                    preds.notes)
    gt_set = set(gt.tokens)
    missing = tuple(t for t in gt.tokens if t not in preds.trajectories and t not in preds.invalid)
    if missing and not allow_missing:
        raise ValueError(f"{preds.path}: {len(missing)} of {len(gt)} GT tokens have no prediction "
                         f"(first: {list(missing[:5])}); pass allow_missing (CLI: --allow-missing) to count "
                         "them and score the rest")
    index = np.array([i for i, t in enumerate(gt.tokens) if t in preds.trajectories], dtype=np.int64)
    pred = (np.stack([preds.trajectories[gt.tokens[i]] for i in index]) if index.size
            else np.zeros((0, HORIZON, 2)))
    invalid = {t: preds.invalid[t] for t in gt.tokens if t in preds.invalid}
    extra = tuple(sorted(t for t in preds.tokens if t not in gt_set))
    if extra:
        logger.info("%s: %d predicted tokens are not in the GT and are ignored", preds.path, len(extra))
    return PlanningAlignment(index, pred, missing, invalid, extra)


# --------------------------------------------------------------------------------------------- NaviTrace


@dataclass(frozen=True)
class NaviTracePrediction:
    """One NaviTrace prediction row.

    Attributes:
        sample_id: Dataset sample id.
        embodiment: ``Human`` / ``Legged Robot`` / ``Wheeled Robot`` / ``Bicycle``.
        trace: (n, 2) float64 normalised image coordinates (x = col / W, y = row / H), or None when invalid.
        text: Raw model output when the row came as text.
        error: Why the row is invalid (None when ``trace`` is set).
    """

    sample_id: str
    embodiment: str
    trace: np.ndarray | None
    text: str | None = None
    error: str | None = None


def load_navitrace_predictions(path: str | Path, parse: Callable[[str], Any] | None = None
                               ) -> dict[tuple[str, str], NaviTracePrediction]:
    """Load NaviTrace predictions from a JSONL of ``{"sample_id", "embodiment", "trace" | "text"}`` rows.

    Args:
        path: The JSONL file.
        parse: Text parser (``text -> (n, 2) array-like``; may raise ``ValueError`` or return None for
            unparseable text). When None, rows with ``text`` and no ``trace`` keep ``trace=None``,
            ``error=None`` and their ``text``, for the scorer to parse with the preset's own parser.

    Returns:
        ``{(sample_id, embodiment): prediction}``; an unparseable or malformed trace (wrong shape, strings or
        booleans as coordinates, non-finite, beyond :data:`~rbencore_nav.core.numbers.NAVITRACE_LIMIT`) is
        an invalid row with a reason.

    Raises:
        ValueError: Invalid JSON, a repeated key, a duplicate (sample_id, embodiment), a missing / non-string
            ``sample_id``, an unknown ``embodiment`` or a non-string ``text``, naming the file, line and field.
    """
    from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: prediction file not found")
    out: dict[tuple[str, str], NaviTracePrediction] = {}
    for lineno, row in iter_jsonl(p):
        where = f"{p}:{lineno}"
        if "sample_id" not in row or "embodiment" not in row:
            raise ValueError(f"{where}: row {lineno} needs 'sample_id' and 'embodiment'")
        sid, emb = row["sample_id"], row["embodiment"]
        if not isinstance(sid, str) or not sid:
            raise ValueError(f"{where}: field 'sample_id' must be a non-empty string, got {sid!r}")
        if emb not in EMBODIMENTS:
            raise ValueError(f"{where}: sample {sid!r}: field 'embodiment' must be one of {list(EMBODIMENTS)}, "
                             f"got {emb!r}")
        if row.get("text") is not None and not isinstance(row["text"], str):
            raise ValueError(f"{where}: sample {sid!r}: field 'text' must be a string, got {row['text']!r}")
        key = (sid, emb)
        if key in out:
            raise ValueError(f"{where}: row {lineno}: duplicate prediction for {key}")
        out[key] = _nav_row(row, key, parse, where)
    return out


def _nav_row(row: Mapping[str, Any], key: tuple[str, str], parse: Callable[[str], Any] | None,
             where: str) -> NaviTracePrediction:
    text = row.get("text")
    value = row.get("trace")
    error = None
    if value is None and text is not None:
        if parse is None:  # left to the scorer (e.g. navitrace.score_response with the preset's parser)
            return NaviTracePrediction(key[0], key[1], None, text, None)
        try:
            value = parse(text)
        except ValueError as exc:
            value, error = None, f"unparseable: {exc}"
        if value is None and error is None:
            error = "unparseable text"
    elif value is None:
        error = "no trace"
    trace = None
    if value is not None:
        trace, error = _nav_trace(value)
    return NaviTracePrediction(key[0], key[1], trace, text, error)


def _nav_trace(value: Any) -> tuple[np.ndarray | None, str | None]:
    try:
        arr = real_array(value)
    except ValueError as exc:
        return None, f"trace is not a list of [x, y] number pairs ({exc})"
    if arr.size == 0:
        return None, "empty trace"
    if arr.ndim != 2 or arr.shape[1] != 2:
        return None, f"trace must be (n, 2), got {arr.shape}"
    if not np.isfinite(arr).all():
        return None, "non-finite trace point"
    if out_of_range(arr, NAVITRACE_LIMIT):
        return None, f"trace point out of range (|x| or |y| > {NAVITRACE_LIMIT:g} image sizes)"
    return arr, None
