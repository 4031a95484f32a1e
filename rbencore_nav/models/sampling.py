"""Exact tempered sampling that records log q of what it drew: inside ``transformers``' ``generate``
(:class:`GumbelSampler`) and in a key/value-cached decode loop that drops finished rows (:func:`sample_rows`).

:class:`GumbelSampler` is a ``LogitsProcessor`` for ``generate(do_sample=False)``: at each step it turns the raw
logits into the sampling distribution ``log softmax(logits / T)`` (suppressed tokens at ``-inf``), remembers it,
and returns it plus Gumbel noise, so that the greedy ``argmax`` is an exact draw from that distribution (the
Gumbel-max trick). At the next step it reads the token that was drawn and adds its log-probability to the row's
running sum, until the row emits an end token. After ``generate`` returns, :meth:`GumbelSampler.finish` adds the
last step. The result is log q of exactly the sampled tokens at the sampling temperature, in the float32
arithmetic of the forward pass that produced them, for O(rows x vocabulary) memory (``output_logits`` would keep
every step).

The noise comes from its own ``torch.Generator``, seeded per call, so a call's samples depend only on its seed and
inputs, never on the global RNG. The uniform draws are also cheaper on a CPU than ``torch.multinomial``.

:func:`sample_rows` draws from the same distribution but runs its own decode loop on the model's forward pass: one
prefill, then one token per live row and step, and finished rows are dropped from the batch and its key/value
cache as they end (``generate`` steps every row until the longest one ends: for K posterior candidates of typical
length 60 and longest 200 that is three times the row-steps). Its noise is per ROW (one generator per row), so a
row's sample does not depend on the rest of its batch: a batch of demos x K candidates can be split into passes
of any size (the memory bound of :meth:`~rbencore_nav.models.reasoner.Qwen3VLReasoner.propose`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from transformers import LogitsProcessor


class GumbelSampler(LogitsProcessor):
    """Temperature-``T`` sampling through greedy decoding, with the sampled sequence's log-probability.

    Args:
        temperature: T > 0.
        seed: Seed of the noise generator.
        eos_ids: End tokens (a row stops accumulating after drawing one).
        suppress: Token ids that are never drawn (renormalised away).
    """

    def __init__(self, temperature: float, seed: int, eos_ids: Sequence[int], suppress: Sequence[int] = ()) -> None:
        if not temperature > 0:
            raise ValueError(f"GumbelSampler: temperature must be > 0, got {temperature}")
        self.temperature = float(temperature)
        self.seed = int(seed)
        self.eos_ids = torch.as_tensor(sorted(set(eos_ids)), dtype=torch.long)
        self.suppress = torch.as_tensor(sorted(set(suppress)), dtype=torch.long)
        self._gen: torch.Generator | None = None
        self._prev: torch.Tensor | None = None
        self.log_q: torch.Tensor | None = None
        self.done: torch.Tensor | None = None

    def _accumulate(self, chosen: torch.Tensor) -> None:
        step = self._prev.gather(-1, chosen[:, None])[:, 0].double()
        self.log_q += torch.where(self.done, torch.zeros_like(step), step)
        self.done |= torch.isin(chosen, self.eos_ids.to(chosen.device))

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        if self._prev is None:
            self._gen = torch.Generator(device=scores.device).manual_seed(self.seed % (2 ** 63))
            self.log_q = torch.zeros(scores.shape[0], dtype=torch.float64, device=scores.device)
            self.done = torch.zeros(scores.shape[0], dtype=torch.bool, device=scores.device)
        else:
            self._accumulate(input_ids[:, -1])
        logits = scores.float() / self.temperature
        if self.suppress.numel():
            logits[:, self.suppress.to(logits.device)] = -torch.inf
        logp = torch.log_softmax(logits, dim=-1)
        self._prev = logp
        u = torch.rand(logp.shape, generator=self._gen, device=logp.device).clamp_(min=1e-12)
        return logp - torch.log(-torch.log(u))

    def finish(self, sequences: torch.LongTensor) -> torch.Tensor:
        """Add the last drawn token (``sequences[:, -1]``) and return log q per row (float64, nats)."""
        if self._prev is None:
            raise RuntimeError("GumbelSampler.finish: generate never called the processor")
        self._accumulate(sequences[:, -1].to(self._prev.device))
        self._prev = None
        return self.log_q


def _gumbel_step(logits: torch.Tensor, temperature: float, suppress: torch.Tensor, gens: Sequence[torch.Generator]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """One exact draw per row from ``softmax(logits / T)`` (suppressed ids excluded): ``(tokens, log-probs)``.
    Row i's Gumbel noise comes from ``gens[i]`` (one vocabulary-sized uniform draw per row and step)."""
    lg = logits.float() / temperature
    if suppress.numel():
        lg[:, suppress] = -torch.inf
    logp = torch.log_softmax(lg, dim=-1)
    u = torch.stack([torch.rand(logp.shape[1], generator=g, device=logp.device) for g in gens]).clamp_(min=1e-12)
    tok = torch.argmax(logp - torch.log(-torch.log(u)), dim=-1)
    return tok, logp.gather(-1, tok[:, None])[:, 0].double()


@torch.no_grad()
def sample_rows(model: Any, batch: dict[str, torch.Tensor], next_positions: torch.Tensor, *, temperature: float,
                seeds: Sequence[int], max_new_tokens: int, eos_ids: Sequence[int], suppress: Sequence[int] = (),
                compact_frac: float = 0.125) -> list[tuple[list[int], bool, float]]:
    """Sample a continuation of every row of a left-padded batch with a cached decode loop.

    Each row draws its Gumbel noise from its own generator (``seeds[i]``), one draw per step it is decoded, so the
    noise a row sees does not depend on which other rows share its batch or when they end: the same row sampled
    in another batch gets the same tokens (up to float rounding of the logits across batch shapes, which flips a
    token only at a near-tie of two perturbed scores).

    Args:
        model: A causal LM (forward with ``cache``, ``position_ids``, ``logits_to_keep``).
        batch: Left-padded prompt batch (``input_ids``, ``attention_mask`` and any vision inputs).
        next_positions: ``(B,)`` position id of each row's first new token (Qwen3-VL: the prompt's last M-RoPE
            position + 1; every new token is text, so the three M-RoPE components are equal).
        temperature: T > 0.
        seeds: Seed of each row's Gumbel noise (one per row).
        max_new_tokens: Cap on new tokens per row.
        eos_ids: End tokens (a row ends after drawing one).
        suppress: Token ids that are never drawn.
        compact_frac: Rows are dropped from the batch (and cache) once this fraction of the batch has ended.

    Returns:
        Per row, in order: ``(new ids through the end token, ended, log q of those ids)``.
    """
    dev = batch["input_ids"].device
    if len(seeds) != batch["input_ids"].shape[0]:
        raise ValueError(f"sample_rows: {len(seeds)} seeds for {batch['input_ids'].shape[0]} rows")
    gens = [torch.Generator(device=dev).manual_seed(int(s) % (2 ** 63)) for s in seeds]
    banned = torch.as_tensor(sorted(set(suppress)), dtype=torch.long, device=dev)
    eos = torch.as_tensor(sorted(set(eos_ids)), dtype=torch.long, device=dev)
    out = model(**batch, use_cache=True, logits_to_keep=1)
    cache, logits = out.cache, out.logits[:, -1]
    attn, pos = batch["attention_mask"], next_positions.to(dev).clone()
    n = attn.shape[0]
    ids: list[list[int]] = [[] for _ in range(n)]
    log_q, ended = [0.0] * n, [False] * n
    rows = torch.arange(n, device=dev)  # original index of each batch row
    live = torch.ones(n, dtype=torch.bool, device=dev)
    for step in range(max_new_tokens):
        tok, lp = _gumbel_step(logits, temperature, banned, [gens[i] for i in rows.tolist()])
        is_end = torch.isin(tok, eos)
        for i, t, q, e in zip(rows[live].tolist(), tok[live].tolist(), lp[live].tolist(), is_end[live].tolist(),
                              strict=True):
            ids[i].append(t)
            log_q[i] += q
            ended[i] = e
        live &= ~is_end
        if not bool(live.any()) or step == max_new_tokens - 1:
            break
        if (~live).float().mean() >= compact_frac:
            keep = torch.nonzero(live).flatten()
            cache.batch_select_indices(keep)
            attn, pos, tok, rows = attn[keep], pos[keep], tok[keep], rows[keep]
            live = torch.ones(len(keep), dtype=torch.bool, device=dev)
        attn = torch.cat([attn, torch.ones((attn.shape[0], 1), dtype=attn.dtype, device=dev)], dim=1)
        positions = pos.view(1, -1, 1).expand(3, -1, 1)
        logits = model(input_ids=tok[:, None], attention_mask=attn, position_ids=positions, cache=cache,
                       logits_to_keep=1).logits[:, -1]
        pos += 1
    return [(ids[i], ended[i], log_q[i]) for i in range(n)]
