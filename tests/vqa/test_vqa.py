"""VQA prompt, robust XML parsing, backends (precomputed, local OpenAI-compatible server, transformers path
check) and the cached, resumable runner."""

from __future__ import annotations

import base64
import http.server
import io
import json
import re
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from rbencore_nav.core.records import (
    DRIVING_PRIMITIVES,
    NAVIGATION_PRIMITIVES,
    PrimitiveType,
    ReasoningTrace,
)
from rbencore_nav.datasets.navitrace.samples import make_navitrace_samples
from rbencore_nav.evaluation.navitrace_parquet import iter_navitrace
from rbencore_nav.vqa.backends import (
    VQA_BACKENDS,
    OpenAIBackend,
    PrecomputedBackend,
    VQABackend,
    VQABatchError,
    VQARequest,
    make_vqa_backend,
)
from rbencore_nav.vqa.parse import parse_vqa_response
from rbencore_nav.vqa.prompt import build_vqa_prompt, draw_path_overlay
from rbencore_nav.vqa.runs import run_vqa, vqa_cache_path

FIXTURES = Path(__file__).parent / "fixtures"
NAMES = [t.name for t in NAVIGATION_PRIMITIVES]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):
    return make_navitrace_samples(tmp_path_factory.mktemp("ntv"), n=4, seed=1)


@pytest.fixture(scope="module")
def samples(dataset):
    return list(iter_navitrace(dataset.root))


# ------------------------------------------------------------------------------------------ prompt


def _paper_trajectory(prompt: str) -> tuple[str, np.ndarray]:
    line = re.search(r"^\*\*Trajectory\*\*: (.*)$", prompt, re.M).group(1)
    pts = re.findall(r"\[\s*([\d.]+)\s*,\s*([\d.]+)\s*\]", line)
    return line, np.array(pts, dtype=np.float64)


def test_prompt_reproduces_paper_legged_prompt():
    paper = (FIXTURES / "navitrace_legged_prompt.txt").read_text().rstrip("\n")
    line, pts = _paper_trajectory(paper)
    assert pts.shape == (16, 2)
    ours = build_vqa_prompt("Follow the road to the left", "Wheeled Robot", pts, NAVIGATION_PRIMITIVES)
    # The paper's trajectory line has irregular spacing ("[0.69, 0.72],[0.72, 0.55]", "[0.05 , 0.27]");
    # ours prints one uniform style. Everything else is identical, character for character.
    uniform = re.sub(r"\s*,\s*", ", ", line)
    assert ours == paper.replace(line, uniform)


def test_prompt_golden_structure_and_custom_primitive():
    extra = PrimitiveType("Traffic Rules", "TrafficRules", "navigation", "xml", "Rules of the road that apply.")
    types = (*NAVIGATION_PRIMITIVES, extra)
    prompt = build_vqa_prompt("Go down the road", "Bicycle", np.array([[0.5, 0.95], [0.512345, 0.3]]), types)
    for section in ("###Navigation Reasoning Components", "###Output Format", "###Additional Notes about the Image:",
                    "### Information on General Embodiment Movement Characteristics",
                    "### Your Task Specific Information"):
        assert prompt.count(section) == 1
    for t in types:
        assert f"\n{t.name}: {t.description}\n" in prompt
        assert prompt.count(f"<{t.tag}>\n") == 1 and prompt.count(f"</{t.tag}>") == 1
    assert "<TrafficRules>\nRules of the road that apply.\n</TrafficRules>" in prompt
    assert "**Trajectory**: [[0.50, 0.95], [0.51, 0.30]]\n" in prompt
    assert prompt.endswith("**Your current Embodiment**: Bicycle\n**Task**: Go down the road")
    assert prompt.index("###Navigation") < prompt.index("###Output") < prompt.index("### Your Task")


def test_prompt_rejects_non_xml_primitives():
    with pytest.raises(ValueError, match="xml"):
        build_vqa_prompt("t", "Human", np.zeros((2, 2)), DRIVING_PRIMITIVES)


def test_overlay_draws_on_a_copy(samples):
    s = samples[0]
    img = s.load_image()
    before = np.asarray(img).copy()
    trace = s.gt_traces(s.embodiments[0])[0]
    out = draw_path_overlay(img, trace)
    assert out.size == img.size and out.mode == "RGB"
    np.testing.assert_array_equal(np.asarray(img), before)
    arr = np.asarray(out)
    x, y = (trace[2] + trace[3]) / 2
    assert tuple(arr[int(y), int(x)]) == (255, 0, 0)
    assert (arr != before).any(axis=2).sum() > 50
    with pytest.raises(ValueError, match="non-empty finite"):
        draw_path_overlay(img, np.zeros((0, 2)))


# ------------------------------------------------------------------------------------------- parse


def test_paper_example_parses_into_all_eight_exact():
    text = (FIXTURES / "navitrace_legged_output.txt").read_text()
    got = parse_vqa_response(text, NAVIGATION_PRIMITIVES)
    assert got.ok and got.missing == () and got.extra_tags == () and list(got.texts) == NAMES
    expected = {m.group(1): m.group(2) for m in re.finditer(r"<(\w+)>\n(.*?)\n</\1>", text, re.S)}
    assert got.texts == expected
    assert got.texts["Weather"].startswith("The weather appears to be overcast, with a cloudy sky")
    assert got.texts["Counterfactuals"] == (
        "Action: Attempt to move up the stone steps\nConsequence: The wheeled robot cannot traverse the steps and "
        "would become stuck or damaged.\n\nAction: Move directly towards the parked cars\nConsequence: The robot "
        "would collide with the vehicles, causing damage and potentially obstructing traffic.")


def test_parse_imperfect_responses():
    text = ("Sure! Here is my analysis.\n```xml\n<terrain>\nflat asphalt\n</TERRAIN>\n<Plan>Step 1: go</Plan>\n"
            "<Summary>ignore me</Summary>\n<Move>\nforward\n<Plan>second plan</Plan>\n<Social></Social>\n"
            "<Weather>sunny\n```\nHope this helps!")
    got = parse_vqa_response(text, NAVIGATION_PRIMITIVES)
    assert got.texts == {"Terrain": "flat asphalt", "Plan": "Step 1: go", "Move": "forward", "Weather": "sunny"}
    assert got.repeated == ("Plan",)
    assert got.unclosed == ("Move", "Weather")
    assert got.empty == ("Social",)
    assert got.missing == ("Obstacles", "Affordances", "Social", "Counterfactuals")
    assert got.extra_tags == ("summary",) and not got.ok


def test_parse_mismatched_close_think_block_and_nothing():
    got = parse_vqa_response("<think>\n<Terrain>draft</Terrain>\n</think>\n<Terrain>a\n</Move>b<Obstacles> x "
                             "</Obstacles>", NAVIGATION_PRIMITIVES)
    assert got.texts == {"Terrain": "a", "Obstacles": "x"} and got.unclosed == ("Terrain",)
    none = parse_vqa_response("I cannot help with that.", NAVIGATION_PRIMITIVES)
    assert none.texts == {} and none.missing == tuple(NAMES)
    assert parse_vqa_response("", NAVIGATION_PRIMITIVES).to_dict()["missing"] == NAMES


_tag = st.sampled_from([f"<{n}>" for n in NAMES] + [f"</{n}>" for n in NAMES]
                       + ["<terrain>", "</PLAN>", "<x>", "</", "<", ">", "```", "```xml\n", "<think>", "</think>"])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=20), _tag), max_size=25).map("".join))
def test_parse_never_raises_and_partitions(text):
    got = parse_vqa_response(text, NAVIGATION_PRIMITIVES)
    assert set(got.texts).isdisjoint(got.missing) and set(got.texts) | set(got.missing) == set(NAMES)
    assert all(v and v == v.strip() for v in got.texts.values())
    assert set(got.repeated) | set(got.unclosed) | set(got.empty) <= set(NAMES)
    assert type(got).from_dict(json.loads(json.dumps(got.to_dict()))) == got


_plain = st.text(st.characters(blacklist_characters="<>`", blacklist_categories=("Cs",)), min_size=1,
                 max_size=40).map(str.strip).filter(bool)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from(NAMES), unique=True, min_size=1), st.data())
def test_parse_inverts_render(names, data):
    trace = ReasoningTrace(tuple((n, data.draw(_plain)) for n in names))
    got = parse_vqa_response(trace.render(NAVIGATION_PRIMITIVES), NAVIGATION_PRIMITIVES)
    assert got.texts == dict(trace.steps) and got.repeated == () and got.unclosed == ()


# ---------------------------------------------------------------------------------------- backends


def test_backend_registry():
    assert {"precomputed", "openai", "transformers"} <= set(VQA_BACKENDS.names())
    with pytest.raises(KeyError, match="valid: .*precomputed"):
        make_vqa_backend("gemini")


def test_transformers_backend_clear_error_without_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"model path .*no-such-model does not exist.*nothing is downloaded"):
        make_vqa_backend("transformers", model_path=tmp_path / "no-such-model")
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        make_vqa_backend("transformers", model_path=tmp_path)


def test_precomputed_backend(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text('{"sample_id": "a", "embodiment": "Human", "text": "<Plan>go</Plan>"}\n')
    b = PrecomputedBackend(path)
    img = Image.new("RGB", (4, 4))
    assert b.generate([VQARequest(("a", "Human"), "p", img)]) == ["<Plan>go</Plan>"]
    with pytest.raises(VQABatchError) as exc:
        b.generate([VQARequest(("a", "Human"), "p", img), VQARequest(("b", "Bicycle"), "p", img)])
    assert exc.value.results == {0: "<Plan>go</Plan>"} and "('b', 'Bicycle')" in exc.value.errors[1]
    path.write_text(path.read_text() + "\n" + path.read_text())  # the repeat is on line 3, after a blank line
    with pytest.raises(ValueError, match=r"r\.jsonl:3: the record repeats key"):
        PrecomputedBackend(path)
    path.write_text('{"sample_id": "a", "embodiment": "Human"}\n')
    with pytest.raises(ValueError, match=r"r\.jsonl:1: the record needs string fields"):
        PrecomputedBackend(path)


class _ChatServer:
    """A bounded local OpenAI-compatible server on 127.0.0.1: answers at most ``max_requests`` and stops."""

    def __init__(self, max_requests: int, fail_first: int = 0, status: int = 503) -> None:
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self.fail_first, self.status = fail_first, status
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(body)
                outer.headers.append(dict(self.headers))
                if self.path != "/v1/chat/completions" or len(outer.requests) <= outer.fail_first:
                    self.send_response(outer.status if self.path == "/v1/chat/completions" else 404)
                    self.end_headers()
                    self.wfile.write(b"try again")
                    return
                prompt = body["messages"][0]["content"][1]["text"]
                emb = re.search(r"\*\*Your current Embodiment\*\*: (.*)", prompt).group(1)
                answer = {"choices": [{"message": {"role": "assistant", "content": f"<Move>\n{emb}\n</Move>"}}]}
                data = json.dumps(answer).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.timeout = 0.05
        self.max_requests = max_requests
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        handled = 0
        while not self.stop.is_set() and handled < self.max_requests * 4:  # bounded loop, ends by itself
            self.server.handle_request()
            handled = len(self.requests)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def __enter__(self) -> _ChatServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.server.server_close()


def test_openai_backend_against_local_server(monkeypatch):
    monkeypatch.setenv("RBN_TEST_KEY", "sekret")
    img = Image.new("RGB", (8, 6), (10, 20, 30))
    reqs = [VQARequest((f"s{i}", emb), f"x\n**Your current Embodiment**: {emb}\n**Task**: t", img)
            for i, emb in enumerate(["Human", "Bicycle", "Legged Robot"])]
    with _ChatServer(max_requests=8, fail_first=1) as srv:
        b = OpenAIBackend(srv.url, "tiny-vlm", api_key_env="RBN_TEST_KEY", backoff_s=0.01, concurrency=2,
                          timeout_s=5)
        assert b.generate(reqs) == ["<Move>\nHuman\n</Move>", "<Move>\nBicycle\n</Move>",
                                    "<Move>\nLegged Robot\n</Move>"]
    assert len(srv.requests) == 4  # one 503, retried
    body = srv.requests[-1]
    assert body["model"] == "tiny-vlm" and body["temperature"] == 0.0 and body["seed"] == 0
    url = body["messages"][0]["content"][0]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).size == (8, 6)
    assert all(h.get("Authorization") == "Bearer sekret" for h in srv.headers)


def test_openai_backend_errors(monkeypatch):
    img = Image.new("RGB", (4, 4))
    with _ChatServer(max_requests=2, fail_first=99, status=400) as srv:
        b = OpenAIBackend(srv.url, "m", backoff_s=0.01, retries=3, timeout_s=5)
        with pytest.raises(VQABatchError, match="HTTP 400") as exc:
            b.generate([VQARequest(("a", "Human"), "p", img)])
    assert len(srv.requests) == 1 and exc.value.results == {}  # a 400 is not retried
    with pytest.raises(ValueError, match="base_url must start with http"):
        OpenAIBackend("127.0.0.1:8000", "m")
    monkeypatch.delenv("RBN_UNSET_KEY", raising=False)
    with pytest.raises(ValueError, match="RBN_UNSET_KEY is not set"):
        OpenAIBackend("http://127.0.0.1:1/v1", "m", api_key_env="RBN_UNSET_KEY")


# ------------------------------------------------------------------------------------------ runner


class _Counting(VQABackend):
    name = "counting"

    def __init__(self, inner: VQABackend, fail: set[tuple[str, str]] = frozenset()) -> None:
        self.inner, self.fail, self.calls, self.keys = inner, set(fail), 0, []

    @property
    def fingerprint(self) -> str:
        return self.inner.fingerprint

    def generate(self, requests):
        self.calls += 1
        self.keys += [r.key for r in requests]
        assert all(r.image.size == (128, 96) for r in requests)
        if any(r.key in self.fail for r in requests):
            raise RuntimeError("backend down")
        return self.inner.generate(requests)


def test_run_vqa_caches_and_resumes(tmp_path, dataset, samples):
    n_keys = sum(len(s.embodiments) for s in samples)
    b = _Counting(PrecomputedBackend(dataset.responses))
    first = run_vqa(samples, b, NAVIGATION_PRIMITIVES, tmp_path / "c", batch_size=3)
    assert b.calls == -(-n_keys // 3) == first.n_backend_calls and len(b.keys) == n_keys
    assert len(first.results) == n_keys and not any(r.cached for r in first.results)
    assert len(list((tmp_path / "c").glob("*.json"))) == n_keys
    again = _Counting(PrecomputedBackend(dataset.responses))
    second = run_vqa(iter(samples), again, NAVIGATION_PRIMITIVES, tmp_path / "c", batch_size=3)
    assert again.calls == 0 and all(r.cached for r in second.results)
    assert [(r.sample_id, r.embodiment, r.text) for r in second.results] == [
        (r.sample_id, r.embodiment, r.text) for r in first.results]
    s0 = samples[0]
    prompt = build_vqa_prompt(s0.task, s0.embodiments[0], s0.gt_traces(s0.embodiments[0])[0] / [128, 96],
                              NAVIGATION_PRIMITIVES)
    path = vqa_cache_path(tmp_path / "c", s0.sample_id, s0.embodiments[0], prompt, b.fingerprint)
    path.unlink()
    third = _Counting(PrecomputedBackend(dataset.responses))
    run_vqa(samples, third, NAVIGATION_PRIMITIVES, tmp_path / "c")
    assert third.keys == [(s0.sample_id, s0.embodiments[0])]
    path.write_text("{broken")
    with pytest.raises(ValueError, match="unreadable"):
        run_vqa(samples, third, NAVIGATION_PRIMITIVES, tmp_path / "c")


def test_run_vqa_isolates_failures_and_reports(tmp_path, dataset, samples):
    bad = (samples[1].sample_id, samples[1].embodiments[0])
    b = _Counting(PrecomputedBackend(dataset.responses), fail={bad})
    rep = run_vqa(samples, b, NAVIGATION_PRIMITIVES, tmp_path / "c", batch_size=1)
    assert [(s, e) for s, e, _ in rep.failures] == [bad] and "RuntimeError: backend down" in rep.failures[0][2]
    d = rep.to_dict()
    assert d["n_failed"] == 1 and d["n_answered"] == d["n_keys"] - 1
    counts = d["per_primitive"]
    assert counts["Weather"]["missing"] == sum("<Weather>" not in r.text for r in rep.results)
    assert counts["Plan"]["repeated"] == sum(r.text.count("<Plan>") > 1 for r in rep.results)
    assert all(c["present"] + c["missing"] == len(rep.results) for c in counts.values())
    assert rep.primitives_by_key()[(samples[0].sample_id, samples[0].embodiments[0])]["Terrain"]
    retry = _Counting(PrecomputedBackend(dataset.responses))
    rep2 = run_vqa(samples, retry, NAVIGATION_PRIMITIVES, tmp_path / "c", batch_size=1)
    assert retry.keys == [bad] and rep2.failures == ()
    fewer = run_vqa(samples, retry, NAVIGATION_PRIMITIVES[:3], tmp_path / "c")  # new prompt -> new keys
    assert retry.calls > 1 and fewer.primitives == ("Terrain", "Obstacles", "Affordances")
    with pytest.raises(ValueError, match="duplicate VQA key"):
        run_vqa(samples + samples[:1], retry, NAVIGATION_PRIMITIVES, tmp_path / "c")
