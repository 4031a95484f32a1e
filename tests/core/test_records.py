"""Records: JSONL round-trips, render/parse round-trips (question and xml styles), the paper's AV example."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rbencore_nav.core.records import (
    DRIVING_PRIMITIVES,
    NAVIGATION_PRIMITIVES,
    Context,
    Demonstration,
    PrimitiveType,
    ReasoningTrace,
    jsonl_line,
    parse_blocks,
    primitive_set,
    write_jsonl,
)
from rbencore_nav.core.strict_json import iter_jsonl

# The paper's App. D example, verbatim (including the missing newline before the driving-plan tag).
PAPER_AV_EXAMPLE = (Path(__file__).parents[1] / "data" / "paper_av_example.txt").read_text(encoding="utf-8")

NONE_ENTRY = " - Notable Objects: None\n   Potential Effects: None"
PAPER_PRIMITIVES = {
    "Mission Goal": "FORWARD",
    "Perception": ("Distance to both sides of road shoulders of current ego-vehicle location:\n"
                   "Current ego-vehicle's distance to left shoulder is 5.5m and right shoulder is 1.5m"),
    "Experience": ("Most similar driving experience from memory with confidence score: 1.00:\n"
                   "The planned trajectory in this experience for your reference:\n"
                   "[(-0.00,0.00), (-0.00,0.00), (-0.00,-0.00), (-0.00,0.16), (-0.01,0.60), (0.01,1.40)]"),
    "Collidable Objects": NONE_ENTRY,
    "Driving Plan": "STOP",
    "Notable Objects": NONE_ENTRY,
}


def _demo(domain: str = "driving") -> Demonstration:
    n = 6 if domain == "driving" else 4
    return Demonstration(id="tok|x", domain=domain,
                         context=Context(images=("a.jpg",), text="ego", task="go" if domain != "driving" else "",
                                         embodiment="Human" if domain != "driving" else ""),
                         action=np.arange(2 * n, dtype=float).reshape(n, 2) / 7.0,
                         primitives={"Mission Goal": "FORWARD"}, meta={"split": "val", "k": [1, 2]})


@pytest.mark.parametrize("record", [
    DRIVING_PRIMITIVES[0], NAVIGATION_PRIMITIVES[2],
    Context(images=("x.jpg", "y.jpg"), text="t\nu", task="task", embodiment="Bicycle"),
    ReasoningTrace((("Mission Goal", "FORWARD"), ("Perception", "a\nb"))),
    ReasoningTrace(),
])
def test_jsonl_round_trip_small_records(tmp_path, record):
    path = tmp_path / "r.jsonl"
    assert write_jsonl(path, [record, record]) == 2
    rows = [r for _, r in iter_jsonl(path)]
    assert [type(record).from_dict(r) for r in rows] == [record, record]


@pytest.mark.parametrize("domain", ["driving", "navigation"])
def test_jsonl_round_trip_demonstration(tmp_path, domain):
    demo = _demo(domain)
    write_jsonl(tmp_path / "d.jsonl", [demo])
    ((_, row),) = iter_jsonl(tmp_path / "d.jsonl")
    back = Demonstration.from_dict(row)
    assert back == demo
    assert np.array_equal(back.action, demo.action) and back.action.dtype == np.float64


def test_the_jsonl_reader_names_the_true_line_after_blank_lines(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"a": 1}\n\n   \n{"b": 2}\n{oops\n', encoding="utf-8")  # the bad row is line 5, the 3rd non-blank
    rows = iter_jsonl(p)
    assert next(rows) == (1, {"a": 1}) and next(rows) == (4, {"b": 2})
    with pytest.raises(ValueError, match=r"bad\.jsonl:5: invalid JSON"):
        next(rows)


def test_the_jsonl_writer_keeps_text_that_str_splitlines_would_split(tmp_path):
    rows = [{"text": "a\u2028b\x0cc\u00e9", "x": float("nan")}, {"text": "\r"}]
    assert jsonl_line(rows[1]) == '{"text": "\\r"}\n'
    assert write_jsonl(tmp_path / "t.jsonl", rows) == 2
    assert (tmp_path / "t.jsonl").read_text(encoding="utf-8").count("\n") == 2 and "\u00e9" in (
        tmp_path / "t.jsonl").read_text(encoding="utf-8")  # UTF-8 as it is, one record a line
    back = list(iter_jsonl(tmp_path / "t.jsonl"))
    assert [n for n, _ in back] == [1, 2] and back[0][1]["text"] == rows[0]["text"] and back[1][1] == rows[1]
    with pytest.raises(ValueError, match="Out of range float"):
        write_jsonl(tmp_path / "strict.jsonl", rows, allow_nan=False)
    assert not (tmp_path / "strict.jsonl").exists()


def test_demonstration_rejects_wrong_action_shape():
    with pytest.raises(ValueError, match="tok"):
        Demonstration(id="tok", domain="driving", context=Context(), action=np.zeros((5, 2)))


@pytest.mark.parametrize("types", [DRIVING_PRIMITIVES, NAVIGATION_PRIMITIVES])
def test_render_parse_round_trip(types):
    # xml blocks are whitespace-stripped by design; question blocks keep a leading indent (" - Notable ...")
    indented = " - indented\n   block" if types[0].style == "question" else "- item\n   more"
    texts = ["one line", "two\nlines", indented, "x"]
    steps = tuple((t.name, texts[i % len(texts)]) for i, t in enumerate(types))
    trace = ReasoningTrace(steps[::-1])  # a non-canonical order
    assert ReasoningTrace.parse(trace.render(types), types) == trace


def test_question_style_layout():
    trace = ReasoningTrace((("Mission Goal", "LEFT"), ("Collidable Objects", NONE_ENTRY)))
    assert trace.render(DRIVING_PRIMITIVES) == (
        "<What is the mission goal?> LEFT\n<What are the collidable objects?>\n" + NONE_ENTRY)


def test_xml_style_layout():
    trace = ReasoningTrace((("Terrain", "grass"), ("Plan", "go left")))
    assert trace.render(NAVIGATION_PRIMITIVES) == "<Terrain>\ngrass\n</Terrain>\n\n<Plan>\ngo left\n</Plan>"


def test_paper_example_parses_into_six_primitives():
    blocks = parse_blocks(PAPER_AV_EXAMPLE, DRIVING_PRIMITIVES, stop="Planned Trajectory:")
    assert [n for n, _ in blocks] == ["Mission Goal", "Perception", "Experience", "Collidable Objects",
                                      "Driving Plan", "Notable Objects"]
    assert dict(blocks) == PAPER_PRIMITIVES


def test_primitive_set_extra_and_only():
    extra = {"name": "Weather Risk", "tag": "<What is the weather risk?>"}
    types = primitive_set("driving", extra=[extra], only=["Weather Risk", "Mission Goal"])
    assert [t.name for t in types] == ["Weather Risk", "Mission Goal"]
    with pytest.raises(ValueError, match="already defined"):
        primitive_set("driving", extra=[{"name": "Perception", "tag": "<x?>"}])
    with pytest.raises(KeyError, match="valid"):
        primitive_set("driving", only=["Nope"])


def test_primitive_type_validates_tag():
    with pytest.raises(ValueError, match="question tag"):
        PrimitiveType("Bad", "no brackets", "driving")
