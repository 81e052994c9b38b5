"""Row gathers whose backward is a gather too.

The gradient of ``table.index_select(0, idx)`` is a scatter-add of the N gradient rows into the
table's M rows, which CPUs run serially (an [143k, 32] -> [17k, 32] scatter: ~14 ms). Grouping
idx's positions by row once (``RowIndex``) turns it into one ``embedding_bag`` sum per table row
(~3 ms for the same sizes), and every gather with the same index (the layers of a pass, keys and
values) shares the grouping. Same values up to float rounding. ``weighted_rows`` does the same for
weighted sums of rows (the edge tables' interpolation), whose native backward zero-fills a whole
table gradient and adds into it row by row.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd import Function


class RowIndex:
    """Rows idx [N] (int64) of some table, with its positions grouped by row for the backward
    of ``take_rows`` (computed on first use per table size and kept; not needed when ``unique``)."""

    def __init__(self, idx: Tensor, *, unique: bool = False) -> None:
        self.idx, self.unique = idx.reshape(-1), unique  # unique: no row twice (backward: one index_copy)
        self._groups: dict[int, tuple[Tensor, Tensor]] = {}

    def groups(self, num_rows: int) -> tuple[Tensor, Tensor]:
        """(positions of idx sorted by row [N], offset of each row's first position [num_rows])."""
        got = self._groups.get(num_rows)
        if got is None:
            got = self._groups[num_rows] = group_by_row(self.idx, num_rows)
        return got


def group_by_row(idx: Tensor, num_rows: int) -> tuple[Tensor, Tensor]:
    """idx [N] int64 rows < num_rows -> (positions sorted by row, stable [N]; offset of each row's
    first position [num_rows]). Sorted as int32 (half the time of int64 on CPU) when rows fit."""
    keys = idx.int() if num_rows < 2**31 else idx
    order = torch.sort(keys, stable=True).indices
    counts = torch.bincount(idx, minlength=num_rows)
    return order, F.pad(counts.cumsum(0)[:-1], (1, 0))


def take_rows(table: Tensor, index: RowIndex) -> Tensor:
    """table [M, C] -> table[index.idx] [N, C]."""
    if torch.is_grad_enabled() and table.requires_grad and index.idx.numel():
        return _TakeRows.apply(table, index)
    return table.index_select(0, index.idx)


class _TakeRows(Function):
    @staticmethod
    def forward(ctx, table: Tensor, index: RowIndex) -> Tensor:  # type: ignore[override]
        ctx.index, ctx.num_rows = index, table.shape[0]
        return table.index_select(0, index.idx)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        index: RowIndex = ctx.index
        if index.unique:
            g = g.reshape(index.idx.shape[0], -1)
            return g.new_zeros(ctx.num_rows, g.shape[1]).index_copy_(0, index.idx, g), None
        order, offsets = index.groups(ctx.num_rows)
        return F.embedding_bag(order, g.reshape(order.shape[0], -1), offsets, mode="sum"), None


def weighted_rows(table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """table [M, C], idx [E, k] int64, w [E, k] -> sum_j w[e, j] table[idx[e, j]], [E, C].
    Gradients reach ``table`` (and ``w``)."""
    if torch.is_grad_enabled() and table.requires_grad and idx.numel():
        return _WeightedRows.apply(table, idx, w)
    return F.embedding_bag(idx, table, per_sample_weights=w, mode="sum")


class _WeightedRows(Function):
    @staticmethod
    def forward(ctx, table: Tensor, idx: Tensor, w: Tensor) -> Tensor:  # type: ignore[override]
        ctx.num_rows, ctx.dtype = table.shape[0], table.dtype
        ctx.save_for_backward(table if ctx.needs_input_grad[2] else None, idx, w)
        return F.embedding_bag(idx, table, per_sample_weights=w, mode="sum")

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, None, Tensor | None]:  # type: ignore[override]
        table, idx, w = ctx.saved_tensors
        grad_table = grad_w = None
        if ctx.needs_input_grad[0]:  # each table row sums the weighted gradients of the entries naming it
            order, offsets = group_by_row(idx.reshape(-1), ctx.num_rows)
            grad_table = F.embedding_bag(order // idx.shape[1], g, offsets, mode="sum",
                                         per_sample_weights=w.reshape(-1)[order].to(g.dtype)).to(ctx.dtype)
        if ctx.needs_input_grad[2]:
            grad_w = (table[idx] * g.unsqueeze(1)).sum(-1).to(w.dtype)
        return grad_table, None, grad_w
