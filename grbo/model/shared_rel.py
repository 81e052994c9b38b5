"""Relative embeddings read by every layer of a pass, with one gradient product for all of them.

Each attention layer reads a group's relative embeddings r [E, n, h] twice: in the scores,
s = r @ u (u [E, h, H] per query), and in the weighted sum, m = a @ r (a [E, H, n]). Plain
autograd forms d r = g_s @ u^T + a^T @ g_m in every layer: two batched products of inner size H
(4 for nano) and an [E, n, h] sum each, about 2 GFLOP/s on a CPU. Here every use only records
its two factors, and the gradient of r is formed once, after the last layer's backward, as one
product of inner size 2 H x layers (``SharedRel``). Same values up to float rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd import Function


class SharedRel:
    """r [E, n, h] (under autograd) for ``rel_scores`` / ``rel_sum``: ``value`` is r detached,
    ``link`` a 0-dim tensor whose backward (after every use's) returns d r to r's graph. (The
    graph holds the factors, not this object: no reference cycle keeps r alive.)"""

    def __init__(self, rel: Tensor) -> None:
        self.value = rel.detach()
        self.factors = _Factors()
        self.link = _Source.apply(rel, self.factors)

    @property
    def shape(self) -> torch.Size:
        return self.value.shape


class _Factors:
    """d r = sum_i left_i [E, n, k_i] @ right_i [E, k_i, h], collected during backward."""

    def __init__(self) -> None:
        self.left: list[Tensor] = []
        self.right: list[Tensor] = []


def rel_scores(rel: SharedRel, u: Tensor) -> Tensor:
    """r @ u: u [E, h, H] -> [E, n, H]."""
    return _Scores.apply(u, rel.link, rel.value, rel.factors)


def rel_sum(att: Tensor, rel: SharedRel) -> Tensor:
    """a @ r: att [E, H, n] -> [E, H, h]."""
    return _Sum.apply(att, rel.link, rel.value, rel.factors)


class _Source(Function):
    @staticmethod
    def forward(ctx, rel: Tensor, factors: _Factors) -> Tensor:  # type: ignore[override]
        ctx.factors, ctx.dtype = factors, rel.dtype
        return rel.new_zeros(())

    @staticmethod
    def backward(ctx, _: Tensor) -> tuple[Tensor | None, None]:  # type: ignore[override]
        f: _Factors = ctx.factors
        if not f.left:
            return None, None
        dt = ctx.dtype  # under autocast the factors may be in a lower precision
        left, right = torch.cat([t.to(dt) for t in f.left], -1), torch.cat([t.to(dt) for t in f.right], 1)
        f.left.clear()
        f.right.clear()
        return torch.bmm(left, right), None


class _Scores(Function):
    @staticmethod
    def forward(ctx, u: Tensor, link: Tensor, value: Tensor, factors: _Factors) -> Tensor:  # type: ignore[override]
        ctx.value, ctx.factors = value, factors
        ctx.save_for_backward(u)
        return torch.bmm(value, u)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, Tensor, None, None]:  # type: ignore[override]
        (u,) = ctx.saved_tensors
        ctx.factors.left.append(g)
        ctx.factors.right.append(u.transpose(1, 2))
        return torch.bmm(ctx.value.to(g.dtype).transpose(1, 2), g), g.new_zeros(()), None, None


class _Sum(Function):
    @staticmethod
    def forward(ctx, att: Tensor, link: Tensor, value: Tensor, factors: _Factors) -> Tensor:  # type: ignore[override]
        ctx.value, ctx.factors = value, factors
        ctx.save_for_backward(att)
        return torch.bmm(att, value)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, Tensor, None, None]:  # type: ignore[override]
        (att,) = ctx.saved_tensors
        ctx.factors.left.append(att.transpose(1, 2))
        ctx.factors.right.append(g)
        return torch.bmm(g, ctx.value.to(g.dtype).transpose(1, 2)), g.new_zeros(()), None, None
