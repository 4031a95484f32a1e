"""Frozen records shared by every stage: primitive types, demonstrations and reasoning traces.

Frames and units:
    * driving actions are ``(6, 2)`` cumulative future waypoints in metres at 0.5 s steps, in the
      GPT-Driver/Agent-Driver frame (x right, y forward, origin at the current ego/LiDAR position);
    * navigation actions are ``(n, 2)`` traces in normalised image coordinates (x = column / W,
      y = row / H, (0, 0) top-left).

Trace text styles:
    * ``question`` (driving, paper App. D): ``<What is the mission goal?> FORWARD`` for one-line answers,
      the tag on its own line followed by the block for multi-line answers; blocks joined by one newline.
    * ``xml`` (navigation, paper App. D legged prompt): ``<Terrain>\\n...\\n</Terrain>``; blocks joined by a
      blank line.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

DOMAINS = ("driving", "navigation")
#: Driving actions: future waypoints per demonstration and the seconds between them. The planning presets
#: (:mod:`rbencore_nav.metrics.planning.conventions`) take their default horizon and dt from here; code above
#: ``metrics`` reads them from the preset.
DRIVING_HORIZON = 6
DRIVING_DT = 0.5


@dataclass(frozen=True)
class PrimitiveType:
    """A hypothesised reasoning primitive.

    Attributes:
        name: Human-readable unique name, e.g. ``"Mission Goal"``.
        tag: For ``question`` style the full question tag (``"<What is the mission goal?>"``); for ``xml``
            style the bare element name (``"Terrain"``).
        domain: ``"driving"`` or ``"navigation"``.
        style: ``"question"`` or ``"xml"``.
        description: What the primitive should contain (used in VQA prompts and docs).
    """

    name: str
    tag: str
    domain: str
    style: str = "question"
    description: str = ""

    def __post_init__(self) -> None:
        if self.style not in ("question", "xml"):
            raise ValueError(f"primitive {self.name!r}: style must be 'question' or 'xml', got {self.style!r}")
        if self.style == "question" and not (self.tag.startswith("<") and self.tag.endswith(">")):
            raise ValueError(f"primitive {self.name!r}: question tag must look like '<...?>', got {self.tag!r}")
        if self.style == "xml" and not re.fullmatch(r"[A-Za-z][\w\-]*", self.tag):
            raise ValueError(f"primitive {self.name!r}: xml tag must be an element name, got {self.tag!r}")

    def to_dict(self) -> dict[str, str]:
        """JSON-serialisable fields."""
        return {"name": self.name, "tag": self.tag, "domain": self.domain, "style": self.style,
                "description": self.description}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PrimitiveType:
        """Inverse of :meth:`to_dict` (``style`` and ``description`` optional)."""
        return cls(name=str(d["name"]), tag=str(d["tag"]), domain=str(d["domain"]),
                   style=str(d.get("style", "question")), description=str(d.get("description", "")))


def _q(name: str, question: str, description: str) -> PrimitiveType:
    return PrimitiveType(name, f"<{question}>", "driving", "question", description)


def _x(name: str, description: str) -> PrimitiveType:
    return PrimitiveType(name, name, "navigation", "xml", description)


DRIVING_PRIMITIVES: tuple[PrimitiveType, ...] = (
    _q("Mission Goal", "What is the mission goal?", "High-level navigation objective (from the ego block)."),
    _q("Perception", "What do you perceive in the scene?", "Detections, predictions, map facts."),
    _q("Notable Objects", "What are the notable objects?", "Objects an LLM flagged as notable (`reasoning`)."),
    _q("Collidable Objects", "What are the collidable objects?", "Rule-based collision-risk objects."),
    _q("Driving Plan", "What is the driving plan?", "Meta action with speed modulation."),
    _q("Experience", "What is a similar past experience?", "Retrieved similar past trajectory."),
)

NAVIGATION_PRIMITIVES: tuple[PrimitiveType, ...] = (
    _x("Terrain", "A detailed analysis of the physical characteristics of the ground surfaces in the scene, "
       "including the types of stepping, rolling, or contact considerations required (e.g., grass vs. sidewalk, "
       "uneven cobblestones, smooth asphalt)."),
    _x("Obstacles", "An identification of specific objects, obstacles, or areas anywhere in the scene that the "
       "embodiment must actively avoid colliding with or entering."),
    _x("Affordances", "Description of specific action capabilities a region of the environment offers to the "
       "robot--such as steppable, jumpable, or gap-crossable--determined by the interplay between the terrain's "
       "physical properties and the robot's kinematic and dynamic limits."),
    _x("Plan", "High-level language description of the overall navigation plan."),
    _x("Move", "Description of primary direction and type of motion required to follow the path (e.g., move "
       "forward, turn left 45 degrees, slow down)."),
    _x("Social", "Description of expected or required social behaviors and conventions that the depicted "
       "trajectory does to maintain safe and cooperative movement around other entities (e.g., move left for "
       "bikers, right for humans or yield to oncoming traffic)."),
    _x("Counterfactuals", "Listing of potential alternative navigation plans and their likely consequences, "
       "presented as pairs of Action and Consequence."),
    _x("Weather", "An analysis of the weather in the environment using subjective language."),
)

_BUILTIN = {"driving": DRIVING_PRIMITIVES, "navigation": NAVIGATION_PRIMITIVES}


def primitive_set(domain: str, extra: Iterable[PrimitiveType | Mapping[str, Any]] = (),
                  only: Sequence[str] | None = None) -> tuple[PrimitiveType, ...]:
    """The canonical primitive list of a domain, plus user-defined extras, optionally restricted.

    Args:
        domain: ``"driving"`` or ``"navigation"``.
        extra: Additional primitives (records or dicts as found in a config file), appended in order.
        only: If given, keep only these names, in this order.

    Returns:
        The ordered tuple of primitive types (canonical order = this order).
    """
    if domain not in _BUILTIN:
        raise KeyError(f"unknown domain {domain!r}; valid: {', '.join(_BUILTIN)}")
    types = list(_BUILTIN[domain])
    for e in extra:
        p = e if isinstance(e, PrimitiveType) else PrimitiveType.from_dict({"domain": domain, **dict(e)})
        if any(t.name == p.name for t in types):
            raise ValueError(f"primitive {p.name!r} already defined for domain {domain!r}")
        types.append(p)
    if only is not None:
        by_name = {t.name: t for t in types}
        missing = [n for n in only if n not in by_name]
        if missing:
            raise KeyError(f"unknown primitives {missing}; valid: {list(by_name)}")
        types = [by_name[n] for n in only]
    return tuple(types)


@dataclass(frozen=True)
class Context:
    """Model input C.

    Attributes:
        images: Image paths (absolute, or relative to the JSONL file's folder).
        text: The text context (driving: ego state + history without the mission goal).
        task: Navigation instruction ("" for driving).
        embodiment: NaviTrace embodiment name ("" for driving).
    """

    images: tuple[str, ...] = ()
    text: str = ""
    task: str = ""
    embodiment: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable fields (image paths as a list)."""
        return {"images": list(self.images), "text": self.text, "task": self.task, "embodiment": self.embodiment}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Context:
        """Inverse of :meth:`to_dict`; absent fields are empty."""
        return cls(images=tuple(d.get("images", ())), text=str(d.get("text", "")), task=str(d.get("task", "")),
                   embodiment=str(d.get("embodiment", "")))


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One expert demonstration (C, A) with the available primitive texts.

    Attributes:
        id: Unique id (nuScenes sample token; ``"<sample_id>|<embodiment>"`` for NaviTrace).
        domain: ``"driving"`` or ``"navigation"``.
        context: The model input.
        action: Expert action as a float64 array, driving ``(6, 2)`` metres, navigation ``(n, 2)`` normalised.
        primitives: ``{primitive name: text}`` for the primitives available for this demonstration.
        meta: Free-form provenance (source file, scene, split, ...); JSON-serialisable.
    """

    id: str
    domain: str
    context: Context
    action: np.ndarray
    primitives: Mapping[str, str] = field(default_factory=dict)
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ValueError(f"demonstration {self.id!r}: domain must be one of {DOMAINS}, got {self.domain!r}")
        action = np.array(self.action, dtype=np.float64)
        if action.ndim != 2 or action.shape[1] != 2 or len(action) == 0:
            raise ValueError(f"demonstration {self.id!r}: action must have shape (n, 2), got {action.shape}")
        if self.domain == "driving" and action.shape[0] != DRIVING_HORIZON:
            raise ValueError(f"demonstration {self.id!r}: driving action must be ({DRIVING_HORIZON}, 2), got "
                             f"{action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"demonstration {self.id!r}: action contains non-finite values")
        action.setflags(write=False)
        object.__setattr__(self, "action", action)
        object.__setattr__(self, "primitives", dict(self.primitives))
        object.__setattr__(self, "meta", dict(self.meta))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Demonstration):
            return NotImplemented
        return (self.id == other.id and self.domain == other.domain and self.context == other.context
                and np.array_equal(self.action, other.action) and dict(self.primitives) == dict(other.primitives)
                and dict(self.meta) == dict(other.meta))

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        """One ``demos.jsonl`` line: the fields with the action as nested lists."""
        return {"id": self.id, "domain": self.domain, "context": self.context.to_dict(),
                "action": self.action.tolist(), "primitives": dict(self.primitives), "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Demonstration:
        """Inverse of :meth:`to_dict`; a missing required field is a ``ValueError`` naming it."""
        for key in ("id", "domain", "context", "action"):
            if key not in d:
                raise ValueError(f"demonstration record {d.get('id', '?')!r}: missing field {key!r}")
        return cls(id=str(d["id"]), domain=str(d["domain"]), context=Context.from_dict(d["context"]),
                   action=np.asarray(d["action"], dtype=np.float64), primitives=dict(d.get("primitives", {})),
                   meta=dict(d.get("meta", {})))


@dataclass(frozen=True)
class ReasoningTrace:
    """An ordered subset of primitives with their texts: one reasoning trace Z.

    Attributes:
        steps: ``((primitive name, text), ...)`` in rendering order. Names are unique.
    """

    steps: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        steps = tuple((str(n), str(t)) for n, t in self.steps)
        names = [n for n, _ in steps]
        if len(set(names)) != len(names):
            raise ValueError(f"reasoning trace repeats a primitive: {names}")
        object.__setattr__(self, "steps", steps)

    @property
    def strategy(self) -> frozenset[str]:
        """The set of primitive names this trace contains."""
        return frozenset(n for n, _ in self.steps)

    @property
    def names(self) -> tuple[str, ...]:
        """Primitive names of the steps, in order."""
        return tuple(n for n, _ in self.steps)

    def text_of(self, name: str) -> str | None:
        """Text of the step named ``name``, or None when the trace has no such step."""
        return dict(self.steps).get(name)

    @classmethod
    def from_demo(cls, demo: Demonstration, names: Sequence[str]) -> ReasoningTrace:
        """The trace made of ``names`` (in that order) with the demonstration's texts."""
        missing = [n for n in names if n not in demo.primitives]
        if missing:
            raise KeyError(f"demonstration {demo.id!r} has no text for primitives {missing}")
        return cls(tuple((n, demo.primitives[n]) for n in names))

    def render(self, types: Sequence[PrimitiveType]) -> str:
        """Render to text in the style of the primitives' domain (see module docstring)."""
        by_name = {t.name: t for t in types}
        blocks = []
        for name, text in self.steps:
            if name not in by_name:
                raise KeyError(f"primitive {name!r} is not among the given types {list(by_name)}")
            blocks.append(_render_block(by_name[name], text))
        styles = {by_name[n].style for n in self.names}
        return ("\n\n" if styles == {"xml"} else "\n").join(blocks)

    @classmethod
    def parse(cls, text: str, types: Sequence[PrimitiveType]) -> ReasoningTrace:
        """Parse rendered text back into a trace (lenient: tags may start anywhere, unknown text ignored).

        A primitive that appears more than once keeps its first occurrence.
        """
        return cls(tuple(parse_blocks(text, types)))

    def to_dict(self) -> dict[str, Any]:
        """``{"steps": [[name, text], ...]}``."""
        return {"steps": [[n, t] for n, t in self.steps]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ReasoningTrace:
        """Inverse of :meth:`to_dict`."""
        return cls(tuple((str(n), str(t)) for n, t in d.get("steps", ())))


def _render_block(ptype: PrimitiveType, text: str) -> str:
    text = text.strip("\n")
    if ptype.style == "xml":
        return f"<{ptype.tag}>\n{text}\n</{ptype.tag}>"
    if "\n" in text or text.startswith(" "):
        return f"{ptype.tag}\n{text}"
    return f"{ptype.tag} {text}" if text else ptype.tag


def _tag_pattern(types: Sequence[PrimitiveType]) -> re.Pattern[str]:
    alts = []
    for t in types:
        alts.append(re.escape(t.tag) if t.style == "question" else re.escape(f"<{t.tag}>"))
    return re.compile("|".join(sorted(alts, key=len, reverse=True)))


def parse_blocks(text: str, types: Sequence[PrimitiveType], stop: str | None = None) -> list[tuple[str, str]]:
    """Split ``text`` into ``(primitive name, text)`` blocks at the primitives' opening tags.

    Args:
        text: Model output or rendered trace.
        types: The primitive types to recognise.
        stop: Optional marker (e.g. ``"Planned Trajectory:"``) after which parsing ends.

    Returns:
        Blocks in order of appearance; the first occurrence of a repeated primitive wins. For xml primitives
        the closing tag ends the block when present (unclosed blocks run to the next opening tag).
    """
    if stop is not None and stop in text:
        text = text[: text.index(stop)]
    by_open = {(t.tag if t.style == "question" else f"<{t.tag}>"): t for t in types}
    matches = list(_tag_pattern(types).finditer(text))
    out: list[tuple[str, str]] = []
    seen: set[str] = set()
    for i, m in enumerate(matches):
        ptype = by_open[m.group(0)]
        end = matches[i + 1].start() if i + 1 < len(matches) else len(text)
        body = text[m.end():end]
        if ptype.style == "xml":
            close = body.find(f"</{ptype.tag}>")
            body = body[:close] if close >= 0 else body
            body = body.strip("\n").strip()
        else:
            body = body[1:] if body.startswith(" ") else body
            body = body.strip("\n").rstrip()
        if ptype.name not in seen:
            seen.add(ptype.name)
            out.append((ptype.name, body))
    return out


def jsonl_line(record: Any, *, allow_nan: bool = True) -> str:
    """One JSON-lines line (with its ``\\n``) of a record: an object with ``to_dict`` or a plain dict / list.

    The one JSONL serialisation of the package (:func:`write_jsonl`, and writers that append line by line): UTF-8
    text as it is (``ensure_ascii=False``); read back with :func:`rbencore_nav.core.strict_json.iter_jsonl`.

    Args:
        record: The record.
        allow_nan: When False a NaN / infinity is a ``ValueError`` instead of a bare ``NaN`` token.

    Returns:
        The line.
    """
    obj = record.to_dict() if hasattr(record, "to_dict") else record
    return json.dumps(obj, ensure_ascii=False, allow_nan=allow_nan) + "\n"


def write_jsonl(path: str | Path, records: Iterable[Any], *, allow_nan: bool = True) -> int:
    """Write records (objects with ``to_dict`` or plain dicts) as JSON lines, atomically: the one JSONL writer.

    Args:
        path: Destination file (replaced whole; a reader never sees a half-written file).
        records: The records, one :func:`jsonl_line` each.
        allow_nan: When False a NaN / infinity is a ``ValueError`` (nothing is written).

    Returns:
        The number of lines written.
    """
    from rbencore_nav.core.provenance import atomic_write_text

    lines = [jsonl_line(r, allow_nan=allow_nan) for r in records]
    atomic_write_text(path, "".join(lines))
    return len(lines)
