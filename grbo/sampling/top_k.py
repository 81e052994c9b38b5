"""Likelihood-based samplers: argmax, temperature, top-k (CAT-K's WOSAC default k = 48) and
top-p. logits [N, K] -> token ids [N]; ``ctx`` is unused here."""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.errors import ConfigError
from grbo.sampling.base import StepContext, register, sample_categorical, top_k_rows


def _check_temperature(temperature: float) -> None:
    if not temperature > 0:
        raise ConfigError(f"sampler temperature={temperature}: must be > 0 (use argmax for greedy)")


@register("argmax")
def argmax(logits: Tensor, ctx: StepContext | None = None, gen: torch.Generator | None = None) -> Tensor:
    """The most likely token."""
    return logits.argmax(-1)


@register("temperature")
def temperature(logits: Tensor, ctx: StepContext | None = None, gen: torch.Generator | None = None, *,
                temperature: float = 1.0) -> Tensor:
    """Sample from softmax(logits / temperature) over the full vocabulary."""
    _check_temperature(temperature)
    return sample_categorical(logits / temperature, gen)


@register("top_k")
def top_k(logits: Tensor, ctx: StepContext | None = None, gen: torch.Generator | None = None, *,
          k: int = 48, temperature: float = 1.0) -> Tensor:
    """Sample among the k most likely tokens, softmax(logit / temperature) renormalised over them."""
    _check_temperature(temperature)
    if k < 1:
        raise ConfigError(f"top_k: k={k} must be >= 1")
    val, idx = top_k_rows(logits, k, sorted=False)  # the draw needs the set, not its order
    pick = sample_categorical(val / temperature, gen)
    return idx.gather(-1, pick.unsqueeze(-1)).squeeze(-1)


@register("top_p")
def top_p(logits: Tensor, ctx: StepContext | None = None, gen: torch.Generator | None = None, *,
          p: float = 0.9, temperature: float = 1.0) -> Tensor:
    """Nucleus sampling: the smallest set of most likely tokens whose probability reaches p
    (at least one token), renormalised."""
    _check_temperature(temperature)
    if not 0 < p <= 1:
        raise ConfigError(f"top_p: p={p} must be in (0, 1]")
    val, idx = (logits / temperature).sort(-1, descending=True)
    prob = torch.softmax(val.float(), -1)
    before = prob.cumsum(-1) - prob  # mass of the strictly more likely tokens
    val = val.masked_fill(before >= p, float("-inf"))
    pick = sample_categorical(val, gen)
    return idx.gather(-1, pick.unsqueeze(-1)).squeeze(-1)
