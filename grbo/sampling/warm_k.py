"""Warm-K sampling (method.md, section 5): for the first ``t_warm`` token steps of a rollout,
take the k most likely tokens and choose the one whose end box is nearest the temporally
aligned state of the previous plan (``ctx.target``: the CAT-K operator with the previous plan in
place of the log); afterwards, and for rows without a target, plain top-k sampling.

Randomness: every call draws exactly what ``top_k`` draws (one categorical sample per row over
the k best logits), also on warm steps where the draw is overridden by the nearest token. So
Warm-K with ``t_warm = 0`` -- or with no valid target -- returns the same ids as ``top_k`` with
the same generator state, and k = 1 is greedy decoding.
"""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.errors import ConfigError
from grbo.sampling.base import StepContext, register, sample_categorical, top_k_rows
from grbo.sampling.catk import corner_distance

DEFAULT_T_WARM = 2


@register("warm_k")
def warm_k(logits: Tensor, ctx: StepContext, gen: torch.Generator | None = None, *,
           k: int = 48, t_warm: int = DEFAULT_T_WARM, temperature: float = 1.0) -> Tensor:
    """logits [N, K] -> ids [N].

    ctx.step < t_warm and ctx.target given: rows with ``ctx.target_valid`` take, among their k
    most likely tokens, the one ending nearest ``ctx.target`` [N, 3] (mean corner distance of
    the canonical boxes ``ctx.box``); all other rows and steps sample from the top k at
    ``temperature``.
    """
    if k < 1:
        raise ConfigError(f"warm_k: k={k} must be >= 1")
    if t_warm < 0:
        raise ConfigError(f"warm_k: t_warm={t_warm} must be >= 0")
    if not temperature > 0:
        raise ConfigError(f"warm_k: temperature={temperature} must be > 0")
    val, idx = top_k_rows(logits, k, sorted=False)  # [N, k], in top_k's order
    pick = sample_categorical(val / temperature, gen)  # the draw of top_k, same RNG use
    if ctx.step < t_warm and ctx.target is not None:
        has = ctx.target_valid if ctx.target_valid is not None else torch.ones_like(pick, dtype=torch.bool)
        if bool(has.any()):
            dist = corner_distance(ctx.candidate_end_poses(idx), ctx.target, ctx.box)  # [N, k]
            pick = torch.where(has, dist.argmin(-1), pick)
    return idx.gather(-1, pick.unsqueeze(-1)).squeeze(-1)
