"""Row gathers whose backward is a gather too.

The gradient of ``table.index_select(0, idx)`` is a scatter-add of the N gradient rows into the
table's M rows, which CPUs run serially (an [143k, 32] -> [17k, 32] scatter: ~14 ms). Grouping
idx's positions by row once (``RowIndex``) turns it into one ``embedding_bag`` sum per table row
(~3 ms for the same sizes), and every gather with the same index (the layers of a pass, keys and
values) shares the grouping. Same values up to float rounding.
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
            order = torch.argsort(self.idx, stable=True)
            rows = torch.arange(num_rows, device=self.idx.device)
            got = self._groups[num_rows] = (order, torch.searchsorted(self.idx[order], rows))
        return got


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
