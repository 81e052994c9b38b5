"""Row gathers whose backward is a gather (grbo.model.gather): the values and gradients of index_select."""

import pytest
import torch

from grbo.model.gather import RowIndex, take_rows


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
