"""Row gathers whose backward is a gather (grbo.model.gather): the values and gradients of index_select
and of weighted row sums (embedding_bag with per-sample weights)."""

import pytest
import torch
import torch.nn.functional as F

from grbo.model.gather import RowIndex, group_by_row, take_rows, weighted_rows


@pytest.mark.parametrize("unique", [False, True])
def test_take_rows_matches_index_select_values_and_gradients(unique):
    g = torch.Generator().manual_seed(0)
    m, c = 50, 7
    idx = torch.randperm(m, generator=g)[:30] if unique else torch.randint(0, m - 5, (400,), generator=g)
    table = torch.randn(m, c, generator=g, requires_grad=True)
    grad = torch.randn(idx.numel(), c, generator=g)
    index = RowIndex(idx, unique=unique)
    for _ in range(2):  # the second call reuses the grouping
        out = take_rows(table, index)
        assert torch.equal(out, table.detach().index_select(0, idx))
        (d_ours,) = torch.autograd.grad(out, table, grad)
        (d_ref,) = torch.autograd.grad(table.index_select(0, idx), table, grad)
        assert torch.allclose(d_ours, d_ref, atol=1e-5)
    if not unique:  # rows never read (the last 5) get zero gradient; repeated rows sum
        assert d_ours[-5:].abs().max() == 0
        row = int(idx[0])
        assert torch.allclose(d_ours[row], grad[idx == row].sum(0), atol=1e-5)


def test_take_rows_without_grad_or_rows():
    table = torch.randn(4, 3, requires_grad=True)
    empty = take_rows(table, RowIndex(torch.zeros(0, dtype=torch.long)))
    assert empty.shape == (0, 3)
    with torch.no_grad():
        assert not take_rows(table, RowIndex(torch.tensor([2, 2]))).requires_grad


def test_weighted_rows_match_embedding_bag_values_and_gradients():
    g = torch.Generator().manual_seed(1)
    m, c, e, k = 60, 5, 300, 6
    idx = torch.randint(0, m - 4, (e, k), generator=g)  # the last 4 rows are never read
    table = torch.randn(m, c, generator=g, requires_grad=True)
    w = torch.rand(e, k, generator=g, requires_grad=True)
    grad = torch.randn(e, c, generator=g)
    ref = F.embedding_bag(idx, table, per_sample_weights=w, mode="sum")
    out = weighted_rows(table, idx, w)
    assert torch.allclose(out, ref, atol=1e-6)
    d_ref = torch.autograd.grad(ref, (table, w), grad)
    d_ours = torch.autograd.grad(out, (table, w), grad)
    for a, b in zip(d_ours, d_ref):
        assert torch.allclose(a, b, atol=1e-5)
    assert d_ours[0][-4:].abs().max() == 0
    row = int(idx[0, 0])  # a row's gradient: the weighted sum of the output gradients that read it
    hits = (idx == row).nonzero()
    want = (w.detach()[hits[:, 0], hits[:, 1]].unsqueeze(1) * grad[hits[:, 0]]).sum(0)
    assert torch.allclose(d_ours[0][row], want, atol=1e-5)


def test_group_by_row_orders_positions_stably_with_row_offsets():
    order, offsets = group_by_row(torch.tensor([3, 0, 3, 1, 0]), 5)
    assert order.tolist() == [1, 4, 3, 0, 2]
    assert offsets.tolist() == [0, 2, 3, 3, 5]  # rows 2 and 4 hold no position
