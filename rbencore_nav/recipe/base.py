"""The base checkpoint of a recipe: a local real Qwen3-VL folder, or the tiny one built offline.

The tiny base is built in two cached steps, each in a content-addressed folder under ``<root>/base/`` (a folder
per configuration and input hash, written to a temporary sibling and renamed, never rebuilt in place, so runs
made with another base keep theirs; a folder is reused when its stamp holds the content hash of the build spec, the
one rule of :func:`rbencore_nav.core.provenance.check_cache`):

1. ``tiny-<hash>``: random weights and a BPE tokenizer trained on our format corpus plus rendered training
   sequences (:func:`rbencore_nav.models.tiny.build_tiny_checkpoint`);
2. ``pretrained-<hash>`` (when ``pretrain.steps > 0``): that model trained as a causal language model on the
   training demonstrations' plain texts (:mod:`rbencore_nav.models.pretrain`) -- the stand-in for a pretrained
   VLM from which every recipe stage starts.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rbencore_nav.core.locks import folder_lock
from rbencore_nav.core.provenance import atomic_write_json, check_cache, config_hash, identity_record
from rbencore_nav.core.records import Demonstration, PrimitiveType
from rbencore_nav.recipe.config import RecipeConfig

log = logging.getLogger(__name__)
STAMP = "rbencore_base.json"


#: The config fields the base checkpoint is built from: the whole ``pretrain`` section, ``model.base_path`` and the
#: ``model.tiny_*`` fields.
BASE_FIELD_PREFIXES = ("pretrain.", "model.base_path", "model.tiny_")


def base_depends_on(param: str) -> bool:
    """Whether the base checkpoint is built from config field ``param`` (``section.key``)."""
    return param.startswith(BASE_FIELD_PREFIXES)


def tokenizer_corpus(demos: Sequence[Demonstration], types: Sequence[PrimitiveType], limit: int = 400,
                     action_format: str = "metres") -> list[str]:
    """Texts that the tiny tokenizer is trained on: our format corpus plus rendered training sequences (actions
    written in ``action_format``)."""
    from rbencore_nav.encore.dropout import all_primitives_sequences
    from rbencore_nav.models.tiny import default_corpus

    corpus = list(default_corpus())
    subset = list(demos)[:limit]
    for kind in ("prior", "posterior"):
        corpus += [s.prompt + "\n" + s.completion for s in all_primitives_sequences(subset, types, kind, action_format)]
    return corpus


def tag_tokens(types: Sequence[PrimitiveType]) -> list[str]:
    """The primitives' opening (and, for xml style, closing) tags, as the tiny tokenizer's whole tokens."""
    out: list[str] = []
    for t in types:
        out += [t.tag] if t.style == "question" else [f"<{t.tag}>", f"</{t.tag}>"]
    return out


def domain_texts(demos: Sequence[Demonstration], types: Sequence[PrimitiveType], paired: Sequence[str] = (),
                 action_format: str = "metres") -> list[str]:
    """The plain-text pretraining documents of ``demos``: each context text, task, primitive text and action
    list on its own (no prompts, tags or headers; see :mod:`rbencore_nav.models.pretrain`), plus, for each primitive
    named in ``paired`` that describes the motion (e.g. the driving plan), its text followed by the demonstration's
    action list: what "change lane left" looks like as a trajectory, the kind of knowledge a pretrained VLM brings
    and a random tiny model lacks. The context is never paired with the action. Action lists are written in
    ``action_format`` (the form the recipe's answers use)."""
    from rbencore_nav.encore.action_format import encode_action
    from rbencore_nav.encore.sequences import action_list_text

    names = [t.name for t in types]
    unknown = sorted(set(paired) - set(names))
    if unknown:
        raise KeyError(f"config pretrain.paired_primitives: unknown primitives {unknown}; valid: {names}")
    texts: list[str] = []
    for d in demos:
        action = action_list_text(encode_action(d.action, d, action_format), d.domain)
        texts += [t for t in (d.context.text, d.context.task) if t]
        texts += [d.primitives[n] for n in names if d.primitives.get(n)]
        texts.append(action)
        texts += [f"{d.primitives[n]}\n{action}" for n in paired if d.primitives.get(n)]
    return texts


def _cached(root: Path, prefix: str, spec: dict[str, Any], build: Any) -> Path:
    """The folder ``root/base/<prefix>-<hash(spec)>``, built by ``build(tmp_folder)`` when absent."""
    out = root / "base" / f"{prefix}-{config_hash(spec)}"
    if check_cache(out / STAMP, spec).valid:
        log.debug("reusing base checkpoint %s", out)
        return out
    with folder_lock(out.parent, what="base cache", wait=True):  # one builder; the others wait, then reuse it
        if check_cache(out / STAMP, spec).valid:
            log.info("reusing base checkpoint %s (built by another process)", out)
            return out
        return _build(out, spec, build)


def _build(out: Path, spec: dict[str, Any], build: Any) -> Path:
    tmp = out.with_name(f".{out.name}.building")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    report = build(tmp)
    atomic_write_json(tmp / STAMP, {**identity_record(spec), "report": report})
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def resolve_base(cfg: RecipeConfig, root: str | Path, demos: Sequence[Demonstration],
                 types: Sequence[PrimitiveType]) -> Path:
    """The base checkpoint folder: ``model.base_path`` if set, else the cached tiny (pretrained) base.

    Args:
        cfg: The recipe config (``model.tiny_*``, ``pretrain``).
        root: The run root; tiny bases live in ``root/base/``.
        demos: The TRAINING demonstrations (tokenizer corpus and pretraining texts; never evaluation data).
        types: Primitive types of the recipe.
    """
    if cfg.model.base_path:
        path = Path(cfg.model.base_path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"model.base_path {path}: no config.json (a local Qwen3-VL checkpoint folder is "
                                    "required; nothing is downloaded)")
        return path
    from rbencore_nav.models.tiny import build_tiny_checkpoint

    root = Path(root)
    corpus = tokenizer_corpus(demos, types, action_format=cfg.data.action_format)
    whole = tag_tokens(types) if cfg.model.tiny_tag_tokens else []
    spec = {"hidden": cfg.model.tiny_hidden, "layers": cfg.model.tiny_layers, "heads": cfg.model.tiny_heads,
            "vocab": cfg.model.tiny_vocab, "seed": cfg.model.tiny_seed, "corpus": config_hash(corpus),
            "max_pixels": cfg.model.max_pixels, "whole_tokens": whole}
    edge = int(round(cfg.model.max_pixels ** 0.5))

    def build_tiny(tmp: Path) -> dict[str, Any]:
        build_tiny_checkpoint(tmp, corpus_texts=corpus, hidden=cfg.model.tiny_hidden, layers=cfg.model.tiny_layers,
                              vocab_size=cfg.model.tiny_vocab, image_edge=edge, seed=cfg.model.tiny_seed,
                              heads=cfg.model.tiny_heads, whole_tokens=whole)
        return {}

    tiny = _cached(root, "tiny", spec, build_tiny)
    p = cfg.pretrain
    if p.steps <= 0:
        return tiny
    texts = domain_texts(demos, types, p.paired_primitives, cfg.data.action_format)
    pspec = {"tiny": tiny.name, "steps": p.steps, "batch_size": p.batch_size, "lr": p.lr,
             "block_size": p.block_size, "seed": cfg.model.tiny_seed, "texts": config_hash(texts)}

    def build_pretrained(tmp: Path) -> dict[str, Any]:
        from rbencore_nav.models.pretrain import pretrain_checkpoint

        rep = pretrain_checkpoint(tiny, tmp, texts, steps=p.steps, batch_size=p.batch_size, lr=p.lr,
                                  block_size=p.block_size, seed=cfg.model.tiny_seed)
        return rep.to_dict()

    return _cached(root, "pretrained", pspec, build_pretrained)


def base_report(base: Path) -> dict[str, Any]:
    """The stamp of a cached tiny base (its build spec as ``config``, the spec's hash and the build report), ``{}``
    for other checkpoints."""
    stamp = Path(base) / STAMP
    return json.loads(stamp.read_text(encoding="utf-8")) if stamp.is_file() else {}
