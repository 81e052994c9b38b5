"""Attention over packed neighbourhoods: only valid queries, grouped by how many neighbours they use.

Neighbourhoods come padded: every query of a batch has ``n`` neighbour columns (the largest count
of any query) and every padded scene, agent or slot is a query too. On real scenes most of that is
padding (a 4-scene training batch: 18% of the map-map columns and 25% of the agent-agent columns
are real edges, half the queries are padding), and attention pays for every column. Here the
queries of one attention type are flattened, invalid ones dropped, the rest sorted by their
*extent* (last real column + 1) and cut into at most ``MAX_BUCKETS`` groups, each trimmed to its
own widest extent (the number of groups minimises columns + a per-group overhead). The layer runs
once per group on gathered rows and the results are written back. Masked columns contribute
exactly nothing to a query's output, so the values are those of the padded computation up to
float rounding; invalid queries keep their input features (their outputs are never read: they
are masked as keys and in every loss).

Shapes: Q queries, M key rows, n neighbour columns, h hidden width, inner = heads x head dim.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.model.attention import GatedAttention, IndexedNeighbours
from grbo.model.gather import RowIndex, take_rows
from grbo.model.shared_rel import SharedRel

MAX_BUCKETS = 4
BUCKET_OVERHEAD_COLUMNS = 4096  # fixed cost of one more group, in (query x column) units (measured on CPU)
# groups at least this wide take ``SharedRel`` under autograd; narrower ones (temporal: <= 6 columns)
# keep autograd's per-use gradients, whose factors would take more memory than the gradient itself
SHARED_REL_MIN_COLUMNS = 16


@dataclass(frozen=True)
class RelTable:
    """Normalised relative embeddings of the real edges of a padded neighbourhood, stored once
    each: rows [E, h] (E >= 1) and, per (query, column), the row holding it: pos [..., n] int64.
    Masked columns point at some real row (finite values that attention ignores)."""

    rows: Tensor
    pos: Tensor

    def with_pos(self, pos: Tensor) -> RelTable:
        return RelTable(self.rows, pos)

    def dense(self) -> Tensor:
        """[..., n, h] embeddings of every column (masked ones hold another edge's)."""
        return self.rows.index_select(0, self.pos.reshape(-1)).view(*self.pos.shape, self.rows.shape[-1])


def real_edge_positions(mask: Tensor) -> Tensor:
    """mask [..., n] -> for each column the index of its edge among the real edges in row-major
    order (masked columns: the previous real edge's, or 0), int64 [..., n]."""
    return (mask.reshape(-1).cumsum(0) - 1).clamp(min=0).view(mask.shape)


@dataclass(frozen=True)
class Bucket:
    """Queries of one group: their rows in the flat features, their neighbours' rows in the flat
    key table, edge masks and (optionally) normalised relative embeddings."""

    rows: Tensor  # [Qb] int64 rows of x
    idx: Tensor  # [Qb, nb] int64 rows of the key table
    mask: Tensor  # [Qb, nb] bool
    rel: Tensor | SharedRel | None  # [Qb, nb, h] (shared by the layers of one pass)
    indexed: IndexedNeighbours | None = None  # the same for ``GatedAttention.forward_indexed`` (inference)
    take: RowIndex | None = None  # rows and idx as ``take_rows`` indices (under autograd)
    keys: RowIndex | None = None


def plan_buckets(rows: Tensor, idx: Tensor, mask: Tensor, rel: RelTable | None, valid: Tensor, *,
                 max_buckets: int = MAX_BUCKETS, overhead: int = BUCKET_OVERHEAD_COLUMNS, heads: int = 0,
                 dtype: torch.dtype = torch.float32) -> list[Bucket]:
    """Group the valid queries of one attention type.

    rows [Q] each query's row in the flat features, idx [Q, n] flat key rows, mask [Q, n], rel
    with pos [Q, n] (or None), valid [Q]. Returns the buckets (none when no query is valid); together
    they hold every valid query exactly once, each with all of its real edges. With ``heads`` (the
    layers' head count) and autograd off, each bucket also carries its ``IndexedNeighbours`` (compute
    dtype ``dtype``), and ``attend`` takes the inference path.
    """
    keep = torch.nonzero(valid.reshape(-1)).squeeze(1)
    q = int(keep.numel())
    if q == 0:
        return []
    n = mask.shape[-1]
    cols = torch.arange(1, n + 1, device=mask.device)
    extent = (mask.index_select(0, keep) * cols).amax(-1).clamp(min=1)  # [q] last real column + 1
    extent, order = torch.sort(extent, stable=True)
    keep = keep[order]
    cuts, widths = _best_cuts(extent, max_buckets, overhead)
    sels = [keep[lo:hi] for lo, hi in zip(cuts[:-1], cuts[1:])]
    rels: list[Tensor | SharedRel | None] = [None] * len(sels)
    if rel is not None:  # one gather for all groups: its backward zero-fills the edge rows once, not per group
        pos = torch.cat([rel.pos[:, :nb].index_select(0, sel).reshape(-1) for sel, nb in zip(sels, widths)])
        dense = take_rows(rel.rows, RowIndex(pos))
        parts = dense.split([int(sel.numel()) * nb for sel, nb in zip(sels, widths)])
        rels = [part.view(int(sel.numel()), nb, -1) for part, sel, nb in zip(parts, sels, widths)]
        if torch.is_grad_enabled() and dense.requires_grad:  # one gradient product for all layers
            rels = [SharedRel(part) if nb >= SHARED_REL_MIN_COLUMNS else part for part, nb in zip(rels, widths)]
    out, grad = [], torch.is_grad_enabled()
    indexed = bool(heads) and not grad
    for sel, nb, r in zip(sels, widths, rels):
        b_rows, b_idx = rows.index_select(0, sel), idx[:, :nb].index_select(0, sel)
        b_mask = mask[:, :nb].index_select(0, sel)
        fast = IndexedNeighbours.build(b_idx, b_mask, r, heads, dtype) if indexed else None  # type: ignore[arg-type]
        out.append(Bucket(rows=b_rows, idx=b_idx, mask=b_mask, rel=r, indexed=fast,
                          take=RowIndex(b_rows, unique=True) if grad else None, keys=RowIndex(b_idx) if grad else None))
    return out


def _best_cuts(extent: Tensor, max_buckets: int, overhead: int) -> tuple[list[int], list[int]]:
    """Row boundaries [0, .., q] of equal-size groups of the sorted extents [q] and each group's
    widest extent, for the group count (1 .. max_buckets) with the least sum of rows x width +
    groups x overhead."""
    q = int(extent.numel())
    best: tuple[list[int], list[int]] | None = None
    best_cost = 0
    for k in range(1, min(max_buckets, q) + 1):
        cuts = [round(i * q / k) for i in range(k + 1)]
        widths = [int(w) for w in extent[torch.tensor(cuts[1:], device=extent.device) - 1].tolist()]
        cost = sum((hi - lo) * w for lo, hi, w in zip(cuts[:-1], cuts[1:], widths)) + k * overhead
        if best is None or cost < best_cost:
            best, best_cost = (cuts, widths), cost
    assert best is not None
    return best


def attend(layer: GatedAttention, x: Tensor, k: Tensor, v: Tensor, buckets: list[Bucket], *,
           recompute: bool = False) -> Tensor:
    """One attention layer over packed queries: x [Q, h], key table k, v [M, inner] -> [Q, h]
    (rows in no bucket are returned unchanged). ``recompute``: under autograd, rebuild each
    bucket's per-edge intermediates in backward instead of storing them
    (``GatedAttention.forward_gathered``)."""
    if not torch.is_grad_enabled() or any(b.take is None for b in buckets):
        for b in buckets:
            if b.indexed is not None and not torch.is_grad_enabled():
                out = layer.forward_indexed(x.index_select(0, b.rows), k, v, b.indexed)
            else:
                out = layer.forward_gathered(x.index_select(0, b.rows), k, v, b.idx, b.rel, b.mask, recompute=recompute)
            x = x.index_copy(0, b.rows, out)
        return x
    if not buckets:
        return x
    # under autograd: one copy of x for all groups (each index_copy clones x, forward and backward)
    outs = [layer.forward_gathered(take_rows(x, b.take), k, v, b.idx, b.rel, b.mask, recompute=recompute,  # type: ignore[arg-type]
                                   keys=b.keys) for b in buckets]
    return x.index_copy(0, torch.cat([b.rows for b in buckets]), torch.cat(outs) if len(outs) > 1 else outs[0])
