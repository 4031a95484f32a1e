"""The tiny offline Qwen3-VL checkpoint and the shared loading path (rbencore_nav.models.tiny / .loading)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rbencore_nav.core.records import DRIVING_PRIMITIVES, NAVIGATION_PRIMITIVES
from rbencore_nav.encore.sequences import ACTION_HEADER
from rbencore_nav.models.loading import load_base, load_image_processor, read_chat_template
from rbencore_nav.models.tiny import (
    CHAT_TEMPLATE,
    SPECIAL_TOKENS,
    build_tiny_checkpoint,
    default_corpus,
    mrope_section,
    tiny_config,
)

EXPECTED_FILES = {"config.json", "generation_config.json", "model.safetensors", "tokenizer.json",
                  "tokenizer_config.json", "preprocessor_config.json", "chat_template.jinja"}


@pytest.fixture(scope="module")
def base(tiny_ckpt):
    return load_base(tiny_ckpt, max_pixels=64 * 64)


def test_checkpoint_layout_and_load(tiny_ckpt, base):
    model, proc = base
    assert EXPECTED_FILES <= {p.name for p in tiny_ckpt.iterdir()}
    assert type(model).__name__ == "Qwen3VLForConditionalGeneration"
    assert model.device.type == "cpu" and model.dtype == torch.float32
    assert not model.training
    tok = proc.tokenizer
    assert len(tok) == 512 == model.config.text_config.vocab_size
    ids = [tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS]
    assert ids == list(range(512 - len(SPECIAL_TOKENS), 512))  # Qwen order, after the learned vocabulary
    assert model.config.image_token_id == tok.convert_tokens_to_ids("<|image_pad|>")
    assert model.config.vision_start_token_id == tok.convert_tokens_to_ids("<|vision_start|>")
    assert set(model.generation_config.eos_token_id) == {tok.convert_tokens_to_ids("<|im_end|>"),
                                                         tok.convert_tokens_to_ids("<|endoftext|>")}
    assert tok.pad_token == "<|endoftext|>"
    assert read_chat_template(tiny_ckpt, tok) == CHAT_TEMPLATE


def test_chat_template_golden(base):
    _, proc = base
    msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "image"}, {"type": "text", "text": "Go."}]}]
    assert proc.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True) == (
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|><|vision_start|><|image_pad|><|vision_end|>"
        "Go.<|im_end|>\n<|im_start|>assistant\n")
    msgs = [{"role": "user", "content": "Hi"}, {"role": "assistant", "content": [{"type": "text", "text": "Ok"}]}]
    assert proc.apply_chat_template(msgs, tokenize=False) == (
        "<|im_start|>user\nHi<|im_end|>\n<|im_start|>assistant\nOk<|im_end|>\n")


@pytest.mark.parametrize(("hw", "max_pixels", "grid"), [
    ((64, 64), 64 * 64, [1, 4, 4]),      # exact multiple of 32
    ((32, 64), 64 * 64, [1, 2, 4]),      # 32 high, 64 wide
    ((100, 100), 64 * 64, [1, 4, 4]),    # 96x96 = 9216 > 4096 -> floor(100/1.5625/32)*32 = 64
    ((100, 100), 256 * 1024, [1, 6, 6]),  # round(100/32)*32 = 96, within budget
])
def test_image_token_count(tiny_ckpt, base, hw, max_pixels, grid):
    from PIL import Image

    from rbencore_nav.models.loading import build_processor

    _, proc = base
    proc = build_processor(tiny_ckpt, proc.tokenizer, load_image_processor(tiny_ckpt, 32 * 32, max_pixels))
    img = Image.fromarray(np.zeros((*hw, 3), dtype=np.uint8))
    text = proc.apply_chat_template([{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "x"}]}],
                                    tokenize=False, add_generation_prompt=True)
    enc = proc(text=[text], images=[img], return_tensors="pt")
    assert enc["image_grid_thw"].tolist() == [grid]
    n_tokens = int(np.prod(grid)) // 4
    image_id = proc.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert int((enc["input_ids"] == image_id).sum()) == n_tokens == int(enc["mm_token_type_ids"].sum())
    assert tuple(enc["pixel_values"].shape) == (int(np.prod(grid)), 3 * 2 * 16 * 16)


def test_pixel_budget_is_enforced(tiny_ckpt):
    ip = load_image_processor(tiny_ckpt, 2048, 8192)
    assert (ip.size["shortest_edge"], ip.size["longest_edge"]) == (2048, 8192)
    with pytest.raises(ValueError, match="min_pixels"):
        load_image_processor(tiny_ckpt, 8192, 2048)


def test_digits_split_one_by_one(base):
    tok = base[1].tokenizer
    assert tok.tokenize("123.45") == ["1", "2", "3", ".", "4", "5"]
    text = "Planned Trajectory:\n[(-1.25,12.30)]"
    assert tok.decode(tok(text)["input_ids"]) == text
    assert tok("<|im_end|>", add_special_tokens=False)["input_ids"] == [tok.convert_tokens_to_ids("<|im_end|>")]


def test_default_corpus_covers_formats():
    corpus = default_corpus()
    blob = "\n".join(corpus)
    for t in DRIVING_PRIMITIVES:
        assert t.tag in blob
    for t in NAVIGATION_PRIMITIVES:
        assert f"<{t.tag}>" in blob and f"</{t.tag}>" in blob
    for header in ACTION_HEADER.values():
        assert header in blob
    assert corpus == default_corpus()


@pytest.mark.parametrize(("head_dim", "section"), [(16, [4, 2, 2]), (32, [6, 5, 5]), (128, [24, 20, 20])])
def test_mrope_section(head_dim, section):
    assert mrope_section(head_dim) == section and sum(section) == head_dim // 2


def test_tiny_config_constraints(base):
    cfg = tiny_config(base[1].tokenizer, hidden=128, layers=3)
    assert cfg.vision_config.out_hidden_size == cfg.text_config.hidden_size == 128
    assert cfg.text_config.head_dim == 32
    assert sum(cfg.text_config.rope_parameters["mrope_section"]) == 16
    with pytest.raises(ValueError, match="hidden"):
        tiny_config(base[1].tokenizer, hidden=60)


def test_build_is_deterministic(tmp_path, tiny_ckpt):
    from safetensors.torch import load_file

    corpus = default_corpus()
    a = build_tiny_checkpoint(tmp_path / "a", corpus_texts=corpus, seed=0)
    b = build_tiny_checkpoint(tmp_path / "b", corpus_texts=corpus, seed=1)
    assert (a / "tokenizer.json").read_text() == (tiny_ckpt / "tokenizer.json").read_text()
    w0, wa, wb = (load_file(p / "model.safetensors") for p in (tiny_ckpt, a, b))
    assert all(torch.equal(w0[k], wa[k]) for k in w0)
    assert not all(torch.equal(w0[k], wb[k]) for k in w0)


def test_load_base_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_base(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_base(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(ValueError, match="llama"):
        load_base(tmp_path)


def test_moe_checkpoint_loads_through_auto_class(tmp_path, tiny_ckpt, base):
    from transformers import Qwen3VLMoeConfig, Qwen3VLMoeForConditionalGeneration

    dense = base[0].config.to_dict()
    text = {k: dense["text_config"][k] for k in ("vocab_size", "hidden_size", "num_hidden_layers",
                                                  "num_attention_heads", "num_key_value_heads", "head_dim",
                                                  "rope_parameters", "pad_token_id")}
    text.update(num_experts=4, num_experts_per_tok=2, moe_intermediate_size=32, intermediate_size=128)
    cfg = Qwen3VLMoeConfig(text_config=text, vision_config=dense["vision_config"],
                           **{k: dense[k] for k in ("image_token_id", "video_token_id", "vision_start_token_id",
                                                    "vision_end_token_id")})
    torch.manual_seed(0)
    Qwen3VLMoeForConditionalGeneration(cfg).save_pretrained(tmp_path)
    for f in ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json", "chat_template.jinja"):
        (tmp_path / f).write_bytes((tiny_ckpt / f).read_bytes())
    model, proc = load_base(tmp_path)
    assert type(model).__name__ == "Qwen3VLMoeForConditionalGeneration"
    enc = proc(text=["<|im_start|>user\nhi<|im_end|>\n"], return_tensors="pt")
    assert model(**enc).logits.shape[-1] == 512
