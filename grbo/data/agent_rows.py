"""Selecting and scattering agents along the agent axis of batched tensors [B, A, ...].

Used wherever only some agents need computing (the rollout engine decodes the agents that can
matter; post-training re-scores the agents with a valid slot) and the results go back in place.
"""

from __future__ import annotations

import torch
from torch import Tensor


def agents_first(keep: Tensor) -> Tensor:
    """keep [B, A] bool -> [B, A'] indices of the kept agents first (in their order), padded with
    the others; A' = the most kept agents of any row (>= 1)."""
    n = max(1, int(keep.sum(1).max()))
    return torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :n]


def take_agent_rows(t: Tensor, idx: Tensor) -> Tensor:
    """t [B, A, ...] -> [B, A', ...] at agent indices idx [B, A']."""
    i = idx.reshape(*idx.shape, *([1] * (t.dim() - 2))).expand(*idx.shape, *t.shape[2:])
    return t.gather(1, i)


def put_agent_rows(full: Tensor, idx: Tensor, part: Tensor) -> Tensor:
    """Scatter part [B, A', ...] into (a copy of) full [B, A, ...] at agent indices idx [B, A']."""
    i = idx.reshape(*idx.shape, *([1] * (part.dim() - 2))).expand_as(part)
    return full.scatter(1, i, part.to(full.dtype))
