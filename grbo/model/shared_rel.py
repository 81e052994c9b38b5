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


class _Factors:
    """d r = sum_i left_i [E, n, k_i] @ right_i [E, k_i, h], collected during backward."""

    def __init__(self) -> None:
        self.left: list[Tensor] = []
        self.right: list[Tensor] = []


def rel_scores(rel: SharedRel, u: Tensor) -> Tensor:
    """r @ u: u [E, h, H] -> [E, n, H]."""
    return _Use.apply(u, rel.link, rel.value, rel.factors, True)


def rel_sum(att: Tensor, rel: SharedRel) -> Tensor:
    """a @ r: att [E, H, n] -> [E, H, h]."""
    return _Use.apply(att, rel.link, rel.value, rel.factors, False)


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


class _Use(Function):
    """One use of r: r @ x (``right``, x [E, h, H]) or x @ r (x [E, H, n])."""

    @staticmethod
    def forward(ctx, x: Tensor, link: Tensor, value: Tensor, factors: _Factors,  # type: ignore[override]
                right: bool) -> Tensor:
        ctx.value, ctx.factors, ctx.right = value, factors, right
        ctx.save_for_backward(x)
        if right:  # as (x^T r^T)^T: CPU batched matmuls are ~2x slower with a narrow (H-wide) last axis
            return torch.bmm(x.transpose(1, 2), value.transpose(1, 2)).transpose(1, 2)
        return torch.bmm(x, value)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, Tensor, None, None, None]:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        if ctx.right:  # d r += g @ x^T, d x = r^T @ g = (g^T r)^T
            ctx.factors.left.append(g)
            ctx.factors.right.append(x.transpose(1, 2))
            dx = torch.bmm(g.transpose(1, 2), ctx.value.to(g.dtype)).transpose(1, 2)
            return dx, g.new_zeros(()), None, None, None
        ctx.factors.left.append(x.transpose(1, 2))  # d r += x^T @ g, d x = g @ r^T
        ctx.factors.right.append(g)
        return torch.bmm(g, ctx.value.to(g.dtype).transpose(1, 2)), g.new_zeros(()), None, None, None
