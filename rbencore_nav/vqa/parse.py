"""Robust parsing of VQA responses into primitive texts.

:func:`parse_vqa_response` pulls one ``<Tag>...</Tag>`` block per primitive out of a VLM answer and reports
what went wrong in a :class:`VQAParse`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from rbencore_nav.core.records import PrimitiveType
from rbencore_nav.vqa.prompt import xml_types

_TAG_RE = re.compile(r"<\s*(/?)\s*([A-Za-z][\w\-]*)\s*>")
_FENCE_RE = re.compile(r"^\s*```[\w\-]*[ \t]*\n?")


@dataclass(frozen=True)
class VQAParse:
    """Primitive texts parsed from one VQA response, with what went wrong.

    Attributes:
        texts: ``{primitive name: text}`` for primitives with a non-empty block (first occurrence).
        missing: Primitives without usable text (absent, or present but empty), in primitive order.
        repeated: Primitives whose tag opened more than once (the first block is kept).
        unclosed: Primitives whose block had no matching closing tag (it ran to the next known tag).
        extra_tags: Unknown tag names seen (lower-case, first-seen order), e.g. ``("think", "summary")``.
        empty: Primitives whose tag was present but the block empty (also listed in ``missing``).
    """

    texts: Mapping[str, str] = field(default_factory=dict)
    missing: tuple[str, ...] = ()
    repeated: tuple[str, ...] = ()
    unclosed: tuple[str, ...] = ()
    extra_tags: tuple[str, ...] = ()
    empty: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when every primitive was found exactly once, closed and non-empty."""
        return not (self.missing or self.repeated or self.unclosed)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable texts and problem lists."""
        return {"texts": dict(self.texts), "missing": list(self.missing), "repeated": list(self.repeated),
                "unclosed": list(self.unclosed), "extra_tags": list(self.extra_tags), "empty": list(self.empty)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VQAParse:
        """Inverse of :meth:`to_dict`."""
        return cls(texts=dict(d.get("texts", {})), missing=tuple(d.get("missing", ())),
                   repeated=tuple(d.get("repeated", ())), unclosed=tuple(d.get("unclosed", ())),
                   extra_tags=tuple(d.get("extra_tags", ())), empty=tuple(d.get("empty", ())))


def _clean_body(body: str) -> str:
    body = _FENCE_RE.sub("", body, count=1)
    if "```" in body:  # a code fence closes an unterminated block
        body = body[: body.index("```")]
    return body.strip()


def parse_vqa_response(text: str, primitive_types: Sequence[PrimitiveType]) -> VQAParse:
    """Extract ``<Tag>...</Tag>`` primitive blocks from a VLM answer; never raises on any string.

    Robust to surrounding prose, code fences, case differences in tag names, unknown tags, repeated tags
    (first wins), unclosed tags (the block runs to the next known opening tag, a mismatched known closing tag
    or a code fence) and a leading ``<think>...</think>`` section (only the text after it is parsed).

    Args:
        text: The raw response.
        primitive_types: xml-style primitives to look for.

    Returns:
        The :class:`VQAParse`.
    """
    types = xml_types(primitive_types)
    by_tag = {t.tag.lower(): t for t in types}
    text = str(text)
    if "</think>" in text.lower():
        text = text[text.lower().rindex("</think>") + len("</think>"):]
    tokens = [(m.start(), m.end(), bool(m.group(1)), m.group(2).lower()) for m in _TAG_RE.finditer(text)]
    extra = list(dict.fromkeys(name for *_, name in tokens if name not in by_tag))
    opens = [tok for tok in tokens if not tok[2] and tok[3] in by_tag]
    closes = [tok for tok in tokens if tok[2] and tok[3] in by_tag]
    texts: dict[str, str] = {}
    seen: set[str] = set()
    repeated: list[str] = []
    unclosed: list[str] = []
    empty: list[str] = []
    for i, (_, start, _, name) in enumerate(opens):
        ptype = by_tag[name]
        if ptype.name in seen:
            if ptype.name not in repeated:
                repeated.append(ptype.name)
            continue
        seen.add(ptype.name)
        limit = opens[i + 1][0] if i + 1 < len(opens) else len(text)
        close = next((c for c in closes if start <= c[0] < limit), None)
        end = close[0] if close is not None else limit
        if close is None or close[3] != name:
            unclosed.append(ptype.name)
        body = _clean_body(text[start:end])
        if body:
            texts[ptype.name] = body
        else:
            empty.append(ptype.name)
    missing = tuple(t.name for t in types if t.name not in texts)
    order = [t.name for t in types]
    return VQAParse(texts={n: texts[n] for n in order if n in texts}, missing=missing,
                    repeated=tuple(sorted(repeated, key=order.index)), unclosed=tuple(sorted(unclosed, key=order.index)),
                    extra_tags=tuple(extra), empty=tuple(sorted(empty, key=order.index)))
