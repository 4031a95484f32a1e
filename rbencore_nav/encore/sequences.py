"""The one place that renders training / scoring / generation sequences from a demonstration and a trace.

Formats (paper Sec. IV-B, fig. 13):
    * ``prior``      prompt(C)       -> completion(Z, A)   (the policy; also the ``random`` baseline)
    * ``posterior``  prompt(C, A)    -> completion(Z)      (explains a given action in hindsight)
    * ``noreason``   prompt(C)       -> completion(A)      (the no-reasoning baseline)
    * ``forced``     prompt(C) + the action header as the start of the answer -> completion(A)
      (action forcing: the model answers the action directly, no reasoning)
    * ``zeroshot``   prompt(C) asking for native chain-of-thought and the answer format -> (generated only: the
      zero-shot baseline of a base checkpoint without adapter)

``prompt`` is the user-turn text; the chat template and image placeholders are applied later by the model's
processor. ``prefix`` is text that opens the assistant turn but is given, not generated or scored (used by
``forced``). Driving actions render as the paper's AV example: ``Planned Trajectory:\\n[(x1,y1), ...]`` with two
decimals; navigation actions as ``Trace:\\n[[x, y], ...]`` in normalised image coordinates.

Token layout: a completion is the concatenation of its ``segments``, each tokenized on its own and the ids
joined (so training, scoring and the importance weights see the same token boundaries):

* ``prior``: (reasoning, separator + header, action list) -- or (header, action list) without reasoning;
* ``posterior``: (reasoning,);  ``noreason``: (header, action list);  ``forced``: (action list,) after the
  given header prefix.

``action_start`` is the index of the first segment of the action term log p(A | C, Z): the action LIST. The
separator and header before it belong to the reasoning term, because emitting them is the decision to stop
reasoning (after the last primitive the prior either opens another primitive or writes the header). A sampled
reasoning is scored under the prior as ``its sampled ids + ids(separator + header) + ids(list) + <|im_end|>``.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from dataclasses import dataclass

import numpy as np

from rbencore_nav.core.records import Demonstration, PrimitiveType, ReasoningTrace

KINDS = ("prior", "posterior", "noreason", "forced", "zeroshot")
ACTION_HEADER = {"driving": "Planned Trajectory:", "navigation": "Trace:"}
REASONING_ACTION_SEPARATOR = "\n\n"
"""Text between the reasoning and the action in a prior completion (part of the action segment)."""
#: Per domain: one point of an action list (driving: GPT-Driver ``(x,y)`` tuples; navigation: ``[x, y]`` lists).
POINT_FORMAT = {"driving": "({x},{y})", "navigation": "[{x}, {y}]"}

_INSTRUCTION = {
    "driving": "Plan 6 ego waypoints, one per 0.5 s (x right, y forward, metres).",
    "driving_cv_offset": ("Plan 6 ego waypoints, one per 0.5 s (x right, y forward, metres), each written as its "
                          "offset from constant velocity (k x the current velocity)."),
    "navigation": ("Plan the path in the first-person image for the embodiment and task, as normalised image "
                   "coordinates [[x, y], ...] ([0,0] top-left, [1,1] bottom-right), starting near [0.5, 0.95]."),
}
_ASK_PRIOR = "Reason about what matters, then give the {what}."
_ASK_POSTERIOR = "Explain the reasoning behind this expert {what}:\n{action}"
_WHAT = {"driving": "planned trajectory", "navigation": "path"}
_ASK_ZERO_SHOT = ("Think step by step about the scene and what the {what} must do, then give the answer on its own "
                  "lines:\n{header}\n{example}")
_FORMAT_EXAMPLE = {"driving": "[(x1,y1), (x2,y2), (x3,y3), (x4,y4), (x5,y5), (x6,y6)]",
                   "navigation": "[[x1, y1], [x2, y2], ...]"}


@dataclass(frozen=True)
class Sequence:
    """One rendered sequence.

    Attributes:
        kind: One of ``KINDS``.
        demo_id: The demonstration id.
        prompt: User-turn text (no chat template).
        prefix: Given start of the assistant turn ("" except for ``forced``).
        completion: The target text (what is trained / scored / generated).
        images: Image paths of the context.
        reasoning: The reasoning part of the completion ("" when none).
        action: The action part of the completion ("" for ``posterior``).
        segments: Pieces of ``completion`` (their concatenation) that are tokenized separately (module docstring).
        action_start: Index of the first segment of the action term (``len(segments)`` when there is none).
    """

    kind: str
    demo_id: str
    prompt: str
    prefix: str
    completion: str
    images: tuple[str, ...]
    reasoning: str = ""
    action: str = ""
    segments: tuple[str, ...] = ()
    action_start: int = -1

    def __post_init__(self) -> None:
        segments = tuple(self.segments) if self.segments else (self.completion,)
        if "".join(segments) != self.completion:
            raise ValueError(f"sequence {self.demo_id!r}: segments do not concatenate to the completion")
        object.__setattr__(self, "segments", segments)
        start = len(segments) if self.action_start < 0 else self.action_start
        if not 0 <= start <= len(segments):
            raise ValueError(f"sequence {self.demo_id!r}: action_start {start} outside 0..{len(segments)}")
        object.__setattr__(self, "action_start", start)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "demo_id": self.demo_id, "prompt": self.prompt, "prefix": self.prefix,
                "completion": self.completion, "images": list(self.images), "reasoning": self.reasoning,
                "action": self.action, "segments": list(self.segments), "action_start": self.action_start}


def format_action(action: np.ndarray, domain: str, decimals: int = 2) -> str:
    """Render an action in the domain's answer format (header line + list).

    Args:
        action: ``(6, 2)`` metres (driving) or ``(n, 2)`` normalised (navigation).
        domain: ``"driving"`` or ``"navigation"``.
        decimals: Digits after the point.
    """
    a = np.asarray(action, dtype=np.float64)
    point = POINT_FORMAT[domain]
    body = "[" + ", ".join(point.format(x=f"{x:.{decimals}f}", y=f"{y:.{decimals}f}") for x, y in a) + "]"
    return f"{ACTION_HEADER[domain]}\n{body}"


def action_text(demo: Demonstration, action_format: str = "metres", decimals: int = 2) -> str:
    """``demo``'s action in the answer format (header + list) with its numbers written in ``action_format``."""
    from rbencore_nav.encore.action_format import encode_action

    return format_action(encode_action(demo.action, demo, action_format), demo.domain, decimals)


def action_list_text(action: np.ndarray, domain: str, decimals: int = 2) -> str:
    """The action's list alone (no header), e.g. ``[(0.10,4.55), ...]``: how a trajectory reads as plain text."""
    return format_action(action, domain, decimals).split("\n", 1)[1]


def context_prompt(demo: Demonstration, action_format: str = "metres") -> str:
    """The context part of every prompt: instruction (it names the action format), embodiment/task, text context."""
    parts = [_INSTRUCTION[demo.domain if action_format == "metres" else f"{demo.domain}_{action_format}"]]
    if demo.context.embodiment:
        parts.append(f"Embodiment: {demo.context.embodiment}")
    if demo.context.task:
        parts.append(f"Task: {demo.context.task}")
    if demo.context.text:
        parts.append(demo.context.text.strip("\n"))
    return "\n".join(parts)


def render(demo: Demonstration, trace: ReasoningTrace | None, kind: str, types: Seq[PrimitiveType],
           decimals: int = 2, reasoning_text: str | None = None, action_format: str = "metres") -> Sequence:
    """Render ``demo`` (+ ``trace``) in format ``kind``.

    Args:
        demo: The demonstration.
        trace: The reasoning trace (ignored by ``noreason`` and ``forced``; None means empty).
        kind: One of ``KINDS``.
        types: Primitive types used to render the trace.
        decimals: Action digits.
        reasoning_text: Use this reasoning text as is instead of rendering ``trace`` (e.g. a sampled candidate
            that is not well formed, trained as sampled).
        action_format: How the action's numbers are written (:mod:`rbencore_nav.encore.action_format`).

    Returns:
        The rendered :class:`Sequence`.
    """
    if kind not in KINDS:
        raise KeyError(f"unknown sequence kind {kind!r}; valid: {', '.join(KINDS)}")
    ctx = context_prompt(demo, action_format)
    what = _WHAT[demo.domain]
    action = action_text(demo, action_format, decimals)
    if reasoning_text is not None:
        reasoning = reasoning_text
    else:
        reasoning = trace.render(types) if (trace is not None and trace.steps) else ""
    if kind == "posterior":
        prompt = f"{ctx}\n{_ASK_POSTERIOR.format(what=what, action=action)}"
        return Sequence(kind, demo.id, prompt, "", reasoning, demo.context.images, reasoning, "", (reasoning,), 1)
    if kind == "zeroshot":
        ask = _ASK_ZERO_SHOT.format(what=what, header=ACTION_HEADER[demo.domain], example=_FORMAT_EXAMPLE[demo.domain])
        return Sequence(kind, demo.id, f"{ctx}\n{ask}", "", "", demo.context.images, "", "", ("",), 1)
    prompt = f"{ctx}\n{_ASK_PRIOR.format(what=what)}"
    lead, body = action_segments(action, bool(reasoning) and kind == "prior")
    if kind == "prior":
        segments = (reasoning, lead, body) if reasoning else (lead, body)
        return Sequence(kind, demo.id, prompt, "", reasoning + lead + body, demo.context.images, reasoning, action,
                        segments, len(segments) - 1)
    if kind == "noreason":
        return Sequence(kind, demo.id, prompt, "", action, demo.context.images, "", action, (lead, body), 1)
    return Sequence(kind, demo.id, prompt, lead, body, demo.context.images, "", action, (body,), 0)


def action_segments(action: str, after_reasoning: bool) -> tuple[str, str]:
    """``(lead, list)`` of a rendered action: lead = [separator +] header + newline (the stop-reasoning
    decision), list = the action list (what the action term scores)."""
    header, body = action.split("\n", 1)
    lead = f"{REASONING_ACTION_SEPARATOR if after_reasoning else ''}{header}\n"
    return lead, body


def split_output(text: str, domain: str) -> tuple[str, str]:
    """Split generated prior text into ``(reasoning, action_text)`` at the last action header.

    The action text keeps its header; when no header is present the whole text is reasoning and the action
    text is "" (the trajectory parser then reports a parse failure).
    """
    header = ACTION_HEADER[domain]
    idx = text.rfind(header)
    if idx < 0:
        return text.strip(), ""
    return text[:idx].strip(), text[idx:].strip()
