"""CAT-K "closest among top-K" (reference section 5): of the k most likely tokens take the one
whose end box lies nearest ``ctx.target`` (mean corner distance of the canonical boxes); rows
without a valid target sample from the top-k at ``temperature`` (CAT-K: 1e-5, i.e. greedy).
Used by CAT-K fine-tuning (target = logged pose) and by Warm-K (target = previous plan)."""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.errors import ConfigError
from grbo.geometry import box_corners
from grbo.sampling.base import StepContext, register, sample_categorical, top_k_rows


def corner_distance(pose: Tensor, target: Tensor, box: Tensor) -> Tensor:
    """Mean distance between corresponding corners of two equal boxes. pose [N, k, 3],
    target [N, 3], box [N, 2] (length, width) -> [N, k] metres."""
    length, width = box[:, None, 0], box[:, None, 1]
    a = box_corners(pose[..., :2], pose[..., 2], length, width)  # [N, k, 4, 2]
    b = box_corners(target[:, None, :2], target[:, None, 2], length, width)
    return (a - b).norm(dim=-1).mean(-1)


@register("catk")
def closest_among_top_k(logits: Tensor, ctx: StepContext, gen: torch.Generator | None = None, *,
                        k: int = 32, temperature: float = 1e-5) -> Tensor:
    """logits [N, K] -> ids [N]: nearest-to-target among the k most likely tokens."""
    if k < 1:
        raise ConfigError(f"catk: k={k} must be >= 1")
    if not temperature > 0:
        raise ConfigError(f"catk: temperature={temperature} must be > 0")
    val, idx = top_k_rows(logits, k)  # [N, k]
    pick = sample_categorical(val / temperature, gen)
    if ctx.target is not None:
        dist = corner_distance(ctx.candidate_end_poses(idx), ctx.target, ctx.box)
        near = dist.argmin(-1)
        has = ctx.target_valid if ctx.target_valid is not None else torch.ones_like(near, dtype=torch.bool)
        pick = torch.where(has, near, pick)
    return idx.gather(-1, pick.unsqueeze(-1)).squeeze(-1)
