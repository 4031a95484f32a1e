"""A tiny random-initialised Qwen3-VL checkpoint built fully offline (CPU tests, the embedded demo).

The folder written by :func:`build_tiny_checkpoint` has the layout of a real Hugging Face Qwen3-VL checkpoint
(``config.json``, ``generation_config.json``, ``model.safetensors``, ``tokenizer.json`` + ``tokenizer_config.json``,
``preprocessor_config.json``, ``chat_template.jinja``) and loads through the same code path as a real one
(:func:`rbencore_nav.models.loading.load_base`). Constraints of the config: see :func:`tiny_config`.

Example:
    >>> from rbencore_nav.models.tiny import build_tiny_checkpoint, default_corpus
    >>> path = build_tiny_checkpoint("runs/tiny_base", corpus_texts=default_corpus())  # doctest: +SKIP
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rbencore_nav.core.staging import apply_umask

logger = logging.getLogger(__name__)

#: Qwen2/2.5/3 special tokens in Qwen order (real ids start at 151643 with ``<|endoftext|>``).
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>", "<tool_call>", "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>",
    "<|fim_suffix|>", "<|fim_pad|>", "<|repo_name|>", "<|file_sep|>", "<tool_response>", "</tool_response>",
    "<think>", "</think>",
)

#: Minimal chat template with the layout of the Qwen3-VL Instruct template for user turns with images:
#: ``<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>TEXT<|im_end|>\n<|im_start|>assistant\n``.
CHAT_TEMPLATE = (
    "{%- for message in messages %}"
    "{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string %}{{- message['content'] }}"
    "{%- else %}{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' %}{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif item['type'] == 'text' %}{{- item['text'] }}"
    "{%- endif %}{%- endfor %}{%- endif %}"
    "{{- '<|im_end|>\\n' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)

_PATCH = 16
_MERGE = 2
_EXTRA_WORDS = (
    "lane left right ahead behind vehicle car truck pedestrian speed accelerate decelerate constant keep change "
    "turn straight stop yield gap leader distance closing m/s m s km/h ego front rear shoulder road highway "
    "confidence weather sunny rain fog wind temperature history future waypoint trajectory None"
)


def default_corpus(seed: int = 0, n_numbers: int = 64) -> list[str]:
    """A small corpus covering our sequence formats, primitive tags and number formatting.

    Built by rendering synthetic demonstrations of both domains in every sequence kind
    (:func:`rbencore_nav.encore.sequences.render`), so the instruction texts, question tags / xml tags, action
    headers and the waypoint list syntax all appear, plus primitive descriptions and signed decimals.

    Args:
        seed: Seed of the synthetic actions.
        n_numbers: How many random actions per domain to render.

    Returns:
        A list of text documents (deterministic given ``seed``).
    """
    from rbencore_nav.core.records import (
        DRIVING_PRIMITIVES,
        NAVIGATION_PRIMITIVES,
        Context,
        Demonstration,
        ReasoningTrace,
    )
    from rbencore_nav.encore.sequences import KINDS, format_action, render

    rng = np.random.default_rng(seed)
    texts: list[str] = [_EXTRA_WORDS]
    # per domain: primitives, action points and scale, and an example context
    examples = (("driving", DRIVING_PRIMITIVES, 6, 10.0, Context(text="Ego speed 25.3 m/s, lane 2 of 3.")),
                ("navigation", NAVIGATION_PRIMITIVES, 5, 1.0,
                 Context(text="", task="go to the door", embodiment="legged robot")))
    for domain, types, n_pts, scale, ctx in examples:
        texts += [t.description for t in types] + [t.tag for t in types]
        demo = Demonstration(id=f"corpus-{domain}", domain=domain, context=ctx,
                             action=rng.normal(size=(n_pts, 2)) * scale,
                             primitives={t.name: f"{t.name} text" for t in types})
        trace = ReasoningTrace.from_demo(demo, [t.name for t in types])
        for kind in KINDS:
            seq = render(demo, trace, kind, types)
            texts.append(seq.prompt + "\n" + seq.prefix + seq.completion)
        for _ in range(n_numbers):
            texts.append(format_action(rng.normal(size=(n_pts, 2)) * scale, domain))
    return texts


def train_bpe(corpus_texts: Sequence[str], vocab_size: int = 512) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """Train a byte-level BPE with Qwen2's pre-tokenizer (digits split one by one).

    Args:
        corpus_texts: Training documents.
        vocab_size: Target size including the 256-byte alphabet and the Qwen special tokens.

    Returns:
        ``(vocab, merges)`` ready for ``Qwen2Tokenizer(vocab=..., merges=...)``; the specials are not in
        ``vocab`` (they are added afterwards, so their ids follow the learned vocabulary in Qwen order).
    """
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

    if not corpus_texts:
        raise ValueError("train_bpe: corpus_texts is empty")
    n_learn = vocab_size - len(SPECIAL_TOKENS)
    if n_learn < 256:
        raise ValueError(f"train_bpe: vocab_size {vocab_size} leaves fewer than 256 ids for the byte alphabet")
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=n_learn, min_frequency=2, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    bpe.train_from_iterator(list(corpus_texts), trainer=trainer)
    model = json.loads(bpe.to_str())["model"]
    merges = [tuple(m.split(" ", 1)) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    return dict(model["vocab"]), merges


def build_tokenizer(corpus_texts: Sequence[str], vocab_size: int = 512, whole_tokens: Sequence[str] = ()):
    """A ``Qwen2Tokenizer`` over a BPE trained on ``corpus_texts``, with the Qwen specials and chat template.

    Args:
        corpus_texts: BPE training documents.
        vocab_size: BPE vocabulary size (the Qwen specials and ``whole_tokens`` come on top).
        whole_tokens: Strings that become single (non-special) tokens, e.g. the primitives' question tags: a tiny
            model then learns a trace's structure as one decision per primitive instead of spelling each tag.
    """
    from tokenizers import AddedToken
    from transformers import Qwen2Tokenizer

    vocab, merges = train_bpe(corpus_texts, vocab_size)
    tok = Qwen2Tokenizer(vocab=vocab, merges=merges)
    tok.add_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS[1:]])
    if whole_tokens:
        tok.add_tokens([AddedToken(t, special=False, normalized=False) for t in dict.fromkeys(whole_tokens)])
    tok.chat_template = CHAT_TEMPLATE
    return tok


def build_image_processor(image_edge: int = 64, min_edge: int = 32):
    """A torchvision-free Qwen3-VL image processor (16 px patches, 2×2 merge: one token per 32×32 px).

    Args:
        image_edge: Images are downscaled to at most ``image_edge**2`` pixels.
        min_edge: ... and upscaled to at least ``min_edge**2`` pixels.
    """
    from transformers import Qwen2VLImageProcessorPil

    lo, hi = min_edge * min_edge, image_edge * image_edge
    if lo > hi:
        raise ValueError(f"build_image_processor: min_edge {min_edge} > image_edge {image_edge}")
    return Qwen2VLImageProcessorPil(patch_size=_PATCH, temporal_patch_size=2, merge_size=_MERGE,
                                    image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
                                    size={"shortest_edge": lo, "longest_edge": hi})


def mrope_section(head_dim: int) -> list[int]:
    """The (t, h, w) rotary split with ``sum == head_dim // 2`` in Qwen3-VL's proportions (64 -> [24, 20, 20])."""
    half = head_dim // 2
    hw = half * 5 // 16
    return [half - 2 * hw, hw, hw]


def tiny_config(tok, hidden: int = 64, layers: int = 2, heads: int = 4):
    """A tiny ``Qwen3VLConfig`` consistent with ``tok`` (``heads`` attention heads of ``hidden / heads`` dims,
    half as many KV heads; vision depth 2, hidden 32).

    On a CPU the attention kernel's cost at a given width ``hidden`` falls with fewer, wider heads (2 x 32 runs
    about 25 % faster than 4 x 16 at 400 tokens), which is why the demo uses 2 heads.
    """
    from transformers import Qwen3VLConfig

    if hidden % 8 or hidden < 16:
        raise ValueError(f"tiny_config: hidden must be a multiple of 8 and >= 16, got {hidden}")
    if heads not in (2, 4, 8) or hidden % heads or (hidden // heads) % 4:
        raise ValueError(f"tiny_config: heads must be 2, 4 or 8 and divide hidden into a multiple of 4, got {heads}")
    head_dim = hidden // heads
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    text = dict(vocab_size=len(tok), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
                num_attention_heads=heads, num_key_value_heads=heads // 2, head_dim=head_dim,
                max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": 5e5,
                                 "mrope_section": mrope_section(head_dim), "mrope_interleaved": True},
                pad_token_id=ids["<|endoftext|>"])
    vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=_PATCH,
                  temporal_patch_size=2, spatial_merge_size=_MERGE, out_hidden_size=hidden,
                  num_position_embeddings=64, deepstack_visual_indexes=[0])
    return Qwen3VLConfig(text_config=text, vision_config=vision, image_token_id=ids["<|image_pad|>"],
                         video_token_id=ids["<|video_pad|>"], vision_start_token_id=ids["<|vision_start|>"],
                         vision_end_token_id=ids["<|vision_end|>"], tie_word_embeddings=False)


def build_tiny_checkpoint(out_dir: str | Path, *, corpus_texts: Sequence[str], hidden: int = 64, layers: int = 2,
                          vocab_size: int = 512, image_edge: int = 64, seed: int = 0, heads: int = 4,
                          whole_tokens: Sequence[str] = ()) -> Path:
    """Build and save a random-init tiny Qwen3-VL checkpoint folder (deterministic by ``seed``).

    Args:
        out_dir: Destination folder (created; existing files are overwritten).
        corpus_texts: Tokenizer training corpus (e.g. :func:`default_corpus`).
        hidden: Text hidden size (head_dim = hidden / 4).
        layers: Text decoder layers.
        vocab_size: BPE vocabulary size including specials.
        image_edge: Pixel budget of the image processor (at most ``image_edge**2`` pixels per image).
        seed: Seed of the weight initialisation.
        heads: Attention heads (see :func:`tiny_config`).
        whole_tokens: Strings added as single tokens (see :func:`build_tokenizer`).

    Returns:
        The checkpoint folder.
    """
    import torch
    from transformers import Qwen3VLForConditionalGeneration

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = build_tokenizer(corpus_texts, vocab_size, whole_tokens)
    cfg = tiny_config(tok, hidden, layers, heads)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3VLForConditionalGeneration(cfg).eval()
    eos = [tok.convert_tokens_to_ids("<|im_end|>"), tok.convert_tokens_to_ids("<|endoftext|>")]
    model.generation_config.pad_token_id = eos[1]
    model.generation_config.eos_token_id = eos
    model.save_pretrained(out)
    tok.save_pretrained(out)
    (out / "chat_template.jinja").write_text(CHAT_TEMPLATE, encoding="utf-8")
    build_image_processor(image_edge).save_pretrained(out)
    apply_umask(out)  # safetensors writes the weights 0600
    n_params = sum(p.numel() for p in model.parameters())
    logger.info("tiny Qwen3-VL checkpoint: %d parameters, vocab %d", n_params, len(tok))
    logger.debug("tiny Qwen3-VL checkpoint written to %s", out)
    return out
