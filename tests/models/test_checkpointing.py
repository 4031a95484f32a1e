"""Activation checkpointing on the tiny Qwen3-VL with LoRA and a frozen vision tower: the same loss and LoRA
gradients as without it, through the model directly and through the Trainer (``train.gradient_checkpointing``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transformers.modeling_utils as modeling_utils
from transformers import TrainerCallback

from rbencore_nav.core.records import DRIVING_PRIMITIVES, Context, Demonstration, ReasoningTrace
from rbencore_nav.encore.sequences import render
from rbencore_nav.models.reasoner import Qwen3VLReasoner
from rbencore_nav.models.training import completion_loss

TYPES = (DRIVING_PRIMITIVES[0], DRIVING_PRIMITIVES[4])


def _demo(i: int, image: str | None) -> Demonstration:
    rng = np.random.default_rng(i)
    return Demonstration(id=f"d{i}", domain="driving",
                         context=Context(images=(image,) if image else (), text=f"Speed {20 + i} m/s."),
                         action=np.round(rng.normal(size=(6, 2)), 2),
                         primitives={"Mission Goal": "KEEP LANE", "Driving Plan": "KEEP LANE, ACCELERATE"})


DEMOS = [_demo(0, "a.png"), _demo(1, "b.png"), _demo(2, None)]


def _seqs():
    full = ReasoningTrace.from_demo(DEMOS[0], ["Mission Goal", "Driving Plan"])
    return [render(d, full, k, TYPES) for d in DEMOS for k in ("prior", "posterior")]


def _reasoner(tiny_ckpt, image_dir):
    return Qwen3VLReasoner.create(tiny_ckpt, primitive_types=TYPES, domain="driving", image_root=image_dir,
                                  max_new_tokens=8, max_pixels=64 * 64, seed=3)


def _loss_and_grads(r) -> tuple[float, dict[str, torch.Tensor]]:
    r.model.train()
    r.model.zero_grad(set_to_none=True)
    batch = r.collate([r.encode(s) for s in _seqs()])
    labels = batch.pop("labels")
    loss = completion_loss(r.model(**batch), labels)
    loss.backward()
    grads = {n: p.grad.detach().clone() for n, p in r.model.named_parameters() if p.requires_grad}
    r.model.zero_grad(set_to_none=True)
    return float(loss.detach()), grads


def test_checkpointed_loss_and_lora_gradients_equal_plain(tiny_ckpt, image_dir, monkeypatch):
    r = _reasoner(tiny_ckpt, image_dir)
    assert all(".visual." not in n for n in r.trainable_parameters())
    plain_loss, plain = _loss_and_grads(r)
    calls = []
    real = modeling_utils.checkpoint

    def counting(fn, *args, **kwargs):
        calls.append(kwargs.get("use_reentrant"))
        return real(fn, *args, **kwargs)

    monkeypatch.setattr(modeling_utils, "checkpoint", counting)
    base = r.model.get_base_model()
    base.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    base.enable_input_require_grads()
    ckpt_loss, ckpt = _loss_and_grads(r)
    n_layers = len(base.model.language_model.layers)
    assert len(calls) >= n_layers and set(calls) == {False}  # every decoder layer ran checkpointed, non-reentrant
    assert ckpt_loss == pytest.approx(plain_loss, abs=1e-6)
    assert set(ckpt) == set(plain) and len(plain) > 0
    for name in plain:
        assert float((ckpt[name] - plain[name]).abs().max()) <= 1e-6, name
    assert any(float(g.abs().max()) > 0 for g in plain.values())


class _SeenCheckpointing(TrainerCallback):
    def __init__(self) -> None:
        self.seen: list[bool] = []

    def on_step_end(self, args, state, control, model=None, **kwargs):  # noqa: D102
        self.seen.append(bool(model.get_base_model().is_activation_checkpointing))


def test_trainer_with_gradient_checkpointing_trains_the_same_adapter(tiny_ckpt, image_dir, tmp_path):
    adapters, seen = [], []
    for on in (False, True):
        r = _reasoner(tiny_ckpt, image_dir)
        cb = _SeenCheckpointing()
        rep = r.train(_seqs(), output_dir=tmp_path / str(on), max_steps=3, lr=1e-2, batch_size=3, seed=0,
                      save=False, gradient_checkpointing=on, callbacks=[cb], lr_scheduler_type="constant")
        assert rep.steps == 3
        seen.append(cb.seen)
        adapters.append({n: p.detach().clone() for n, p in r.model.named_parameters() if p.requires_grad})
        assert not r.model.get_base_model().is_activation_checkpointing  # switched off after training
    assert seen == [[False] * 3, [True] * 3]
    for name, value in adapters[0].items():
        assert float((adapters[1][name] - value).abs().max()) <= 1e-6, name
