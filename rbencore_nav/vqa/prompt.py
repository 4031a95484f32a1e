"""VQA prompt building and path overlay (paper App. D legged prompt).

:func:`build_vqa_prompt` generates the user-turn text from the primitive list; :func:`draw_path_overlay` draws
the ground-truth path on the scene image. :data:`OVERLAY_VERSION` is part of the VQA cache key.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rbencore_nav.core.records import PrimitiveType
from rbencore_nav.encore.sequences import format_action

_ROLE = (
    "You are a navigation expert for various embodiments including robots and humans. Given a first-person image "
    "view of the current scenario with a planned path overlaid on the image, the coordinates of these 2D points in "
    "normalized image coordinates (ranging from 0 to 1, where [0,0] is the top-left and [1,1] is the "
    "bottom-right), a specified embodiment (e.g., legged robot, wheeled robot, human, or bike), and a navigation "
    "task (e.g., \"Go down the road\"), you will provide a comprehensive, step-by-step, detailed reasoning trace "
    "in full sentences about how the overlaid path on the image solves the given task. Do not explicitly refer to "
    "the trajectory during the reasoning as future readers of your reasoning trace will not see the overlaid path."
    "\nYour reasoning must be provided within the specified XML-style tags for each distinct category.")

#: The paper's per-tag answer templates (App. D legged prompt); other primitives use their description.
OUTPUT_TEMPLATES: dict[str, str] = {
    "Terrain": "Description of physical properties of surface contact patches.",
    "Obstacles": "Identify objects in scene to not hit.",
    "Affordances": ("Region: [Environment region/terrain 1]\nAffordances: [Action capabilities of region/terrain 1]"
                    "\n\nRegion: [Environment region/terrain 2]\nAffordances: [Action capabilities of "
                    "region/terrain 2]\n..."),
    "Plan": "Step 1: [First step in plan]\nStep 2: [Second step in plan]\n...",
    "Move": "Directions of motions.",
    "Social": "Applicable social rules for movement.",
    "Counterfactuals": ("Action: [Alternative action 1]\nConsequence: [Likely result of alternative action 1]\n\n"
                        "Action: [Alternative action 2]\nConsequence: [Likely result of alternative action 2]\n..."),
    "Weather": "Description of the weather.",
}

_IMAGE_NOTES = (
    "###Additional Notes about the Image:\n"
    "  - The image shows a first-person view of the navigation scenario\n"
    "  - The trajectory starts near the bottom center of the image, which corresponds approximately to normalized "
    "coordinate [0.5, 0.95] (representing the current position of the embodiment)\n"
    "  - The trajectory is adapted to the embodiment's abilities and limitations\n"
    "  - The trajectory extends all the way to the goal if the path is visible. If the path is occluded, the "
    "trajectory ends where the path becomes fully obscured, unless the path can be reasonably inferred from the "
    "visible context.")

_EMBODIMENT_NOTES = (
    "### Information on General Embodiment Movement Characteristics\n"
    "  - **Human**: A standard pedestrian. Can navigate stairs and ramps but cannot climb tall obstacles.\n"
    "  - **Wheeled Robot**: A wheeled delivery robot. Behaves like a wheelchair, preferring smooth surfaces such as "
    "walkways and ramps. It cannot use stairs or escalators.\n"
    "  - **Bicycle**: A standard cyclist. Follows traffic regulations and prefers bike lanes or streets. Cannot "
    "navigate stairs.\n"
    "  - **Legged Robot**: A quadruped like ANYmal. Behaves similarly to a human, but it is shorter. It can handle "
    "stairs and escalators.")


def xml_types(primitive_types: Sequence[PrimitiveType]) -> tuple[PrimitiveType, ...]:
    """``primitive_types`` as a tuple, checked: non-empty, all ``xml`` style, tags unique ignoring case."""
    types = tuple(primitive_types)
    if not types:
        raise ValueError("VQA needs at least one primitive type")
    bad = [t.name for t in types if t.style != "xml"]
    if bad:
        raise ValueError(f"VQA primitives must use the 'xml' style; not xml: {bad}")
    lowered = [t.tag.lower() for t in types]
    if len(set(lowered)) != len(lowered):
        raise ValueError(f"VQA primitive tags must be unique ignoring case: {[t.tag for t in types]}")
    return types


def build_vqa_prompt(task: str, embodiment: str, trace_norm: np.ndarray, primitive_types: Sequence[PrimitiveType],
                     templates: Mapping[str, str] | None = None) -> str:
    """The paper's legged VQA prompt (App. D), generated from the primitive list.

    Args:
        task: Navigation instruction.
        embodiment: Embodiment name (e.g. ``"Wheeled Robot"``).
        trace_norm: ``(n, 2)`` GT path in normalised image coordinates (x / W, y / H); printed with two decimals.
        primitive_types: xml-style primitives, in prompt order (user-added ones included).
        templates: Per-tag answer templates overriding :data:`OUTPUT_TEMPLATES`.

    Returns:
        The user-turn text (the overlaid image goes with it).
    """
    types = xml_types(primitive_types)
    tmpl = {**OUTPUT_TEMPLATES, **dict(templates or {})}
    components = "\n".join(f"{t.name}: {t.description}" for t in types)
    formats = "\n\n".join(f"<{t.tag}>\n{tmpl.get(t.tag) or t.description or f'Your {t.name} reasoning.'}\n</{t.tag}>"
                          for t in types)
    trajectory = format_action(np.asarray(trace_norm, dtype=np.float64), "navigation", 2).split("\n", 1)[1]
    return (f"{_ROLE}\n\n###Navigation Reasoning Components\n{components}\n\n###Output Format\n"
            "You must format your final output using the following tags for each corresponding type of reasoning:\n"
            f"{formats}\n\n{_IMAGE_NOTES}\n\n{_EMBODIMENT_NOTES}\n\n### Your Task Specific Information\n"
            f"**Trajectory**: {trajectory}\n**Your current Embodiment**: {embodiment}\n**Task**: {task}")


OVERLAY_VERSION = "v1"  # part of the cache key: change when the drawing changes


def draw_path_overlay(image: Any, trace_px: np.ndarray, colour: tuple[int, int, int] = (255, 0, 0)) -> Any:
    """A copy of ``image`` with the path drawn on it (line, vertex dots, a larger start dot).

    Args:
        image: ``PIL.Image`` (any mode; the result is RGB). Not modified.
        trace_px: ``(n, 2)`` path in pixels (x = column, y = row).
        colour: Line colour.

    Returns:
        A new RGB ``PIL.Image`` of the same size.
    """
    from PIL import ImageDraw

    pts = np.asarray(trace_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise ValueError(f"trace_px must be a non-empty finite (n, 2) array, got shape {pts.shape}")
    out = image.convert("RGB")
    width = max(2, round(min(out.size) / 120))
    draw = ImageDraw.Draw(out)
    xy = [(float(x), float(y)) for x, y in pts]
    if len(xy) > 1:
        draw.line(xy, fill=colour, width=width, joint="curve")
    r = width
    for x, y in xy:
        draw.ellipse((x - r, y - r, x + r, y + r), fill=colour)
    x0, y0 = xy[0]
    draw.ellipse((x0 - 2 * r, y0 - 2 * r, x0 + 2 * r, y0 + 2 * r), outline=colour, width=max(1, width // 2))
    return out
