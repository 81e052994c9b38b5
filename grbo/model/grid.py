"""Uniform-grid candidate lists of keys for radius-neighbour search in large scenes.

A full search compares every query with every key ([Q, N] distances per scene: 3,000 map segments
per agent per step in a WOMD scene). The keys are static (map segments), so ``build_grid`` lists
once, for every square cell of a fine grid (a quarter of the radius wide), the keys within the
radius of any point of the cell; a query then reads its own cell's list: M candidates (the longest
list) instead of N, about 1.35 x the disc's share of the keys plus padding (the 3 x 3 cells of side
radius that a plain bucketing would read hold 2.9 x the disc). The result is the same set of
neighbours as the full search (``attention.radius_neighbors``), nearest first.

Shapes: B scenes, N keys, Q queries, M candidates per cell (padded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.model.attention import EXCLUDED_KEY, radius_neighbors, tie_broken

MAX_CELLS = 1 << 20  # per scene, at cells of the radius; a wider key spread falls back to the full search
FINE_CELLS_PER_RADIUS = 4  # candidate-list cells per radius (finer: shorter lists, more cells)
MAX_TABLE_ENTRIES = 1 << 24  # candidate-list entries of all scenes; above it cells twice as wide (up to the
# radius), then the plain 3 x 3 buckets
_SLACK = 1.001  # lists reach a hair beyond the radius: float rounding never hides a neighbour
_CHUNK_ELEMENTS = 1 << 22  # candidate entries per chunk of queries (key x cell pairs while building lists)


@dataclass(frozen=True)
class GridIndex:
    """Candidate keys of every cell of ``cell`` metres of B scenes (same cell layout for every scene,
    cell (i, j) spans origin + cell * [i, i + 1) x [j, j + 1))."""

    origin: Tensor  # [B, 2] corner of cell (0, 0) per scene, metres
    cell: float
    nx: int
    ny: int
    table: Tensor  # [B, nx * ny + 1, M] int64 key indices per cell, -1 = padding; the last row is empty
    reach: float  # searches of a radius up to this find all their neighbours
    lists: bool  # rows are candidate lists (a query reads its cell's row) or a cell's own keys (3 x 3 rows)

    def repeat_interleave(self, g: int) -> GridIndex:
        """The grid of B scenes as B*G rows (each scene's grid g times in a row)."""
        if g == 1:
            return self
        return GridIndex(origin=self.origin.repeat_interleave(g, 0), cell=self.cell, nx=self.nx, ny=self.ny,
                         table=self.table.repeat_interleave(g, 0), reach=self.reach, lists=self.lists)


def build_grid(key_xy: Tensor, key_valid: Tensor, radius: float, *, lists: bool = True) -> GridIndex | None:
    """Candidate lists of the valid keys [B, N, 2] (mask [B, N]) for searches of radius <= ``radius``;
    ``lists=False``: the keys bucketed in cells of the radius (cheaper to build, 2-3x the candidates
    per query: for a search done once). None when there are no valid keys or the spread would exceed
    ``MAX_CELLS`` cells of the radius."""
    if not bool(key_valid.any()):
        return None
    reach = float(radius) * _SLACK
    big = torch.finfo(key_xy.dtype).max
    lo = torch.where(key_valid.unsqueeze(-1), key_xy, key_xy.new_tensor(big)).amin(1)  # [B, 2]
    hi = torch.where(key_valid.unsqueeze(-1), key_xy, key_xy.new_tensor(-big)).amax(1)
    lo = torch.where(torch.isfinite(lo) & (lo < big), lo, torch.zeros_like(lo))
    span = (hi - lo).clamp(min=0).amax(0)  # [2] widest scene, metres
    if int(((span / reach).floor() + 1).prod()) > MAX_CELLS:
        return None
    if not lists:
        return _bucket(key_xy, key_valid, lo, reach)
    cell = reach / FINE_CELLS_PER_RADIUS
    while cell <= reach:  # coarser cells (longer lists, fewer cells) while the lists are too big
        grid = _candidate_lists(key_xy, key_valid, lo - reach, span + 2 * reach, cell, reach)
        if grid is not None:
            return grid
        cell *= 2
    return _bucket(key_xy, key_valid, lo, reach)


def _candidate_lists(key_xy: Tensor, key_valid: Tensor, origin: Tensor, extent: Tensor, cell: float,
                     reach: float) -> GridIndex | None:
    """The keys within ``reach`` of each cell's square, for cells of ``cell`` metres from ``origin``
    [B, 2] over ``extent`` [2] metres; None when the lists would exceed ``MAX_TABLE_ENTRIES``. Built
    from the keys' side: each valid key against the (2K + 1)^2 cells around its own (K cells span the
    reach), chunked over keys."""
    b, n = key_valid.shape
    nx, ny = (int(v) for v in ((extent / cell).floor().long() + 1).tolist())
    ncell = nx * ny
    k = int(math.ceil(reach / cell))
    d = torch.arange(-k, k + 1, device=key_xy.device)
    dx, dy = d.repeat_interleave(2 * k + 1), d.repeat(2 * k + 1)  # [(2K+1)^2] cell offsets
    rows = torch.nonzero(key_valid.reshape(-1)).squeeze(1)  # flat (scene, key) rows of the valid keys
    groups, keys = [], []
    for part in rows.split(max(1, _CHUNK_ELEMENTS // dx.numel())):
        scene = part // n
        rel = key_xy.reshape(-1, 2)[part] - origin[scene]  # [P, 2] metres from the scene's cell (0, 0)
        ix, iy = (rel / cell).floor().long().unbind(-1)
        cx, cy = ix.unsqueeze(1) + dx, iy.unsqueeze(1) + dy  # [P, (2K+1)^2] candidate cells
        # distance from the key to each candidate cell's square, per axis (0 inside the cell's span)
        gx = (cx * cell - rel[:, :1]).clamp(min=0) + (rel[:, :1] - (cx + 1) * cell).clamp(min=0)
        gy = (cy * cell - rel[:, 1:]).clamp(min=0) + (rel[:, 1:] - (cy + 1) * cell).clamp(min=0)
        keep = (gx * gx + gy * gy <= reach * reach) & (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
        groups.append((scene.unsqueeze(1) * (ncell + 1) + cx * ny + cy)[keep])
        keys.append((part % n).unsqueeze(1).expand_as(keep)[keep])
    table = _group_table(torch.cat(groups), torch.cat(keys), b * (ncell + 1), limit=MAX_TABLE_ENTRIES)
    if table is None:
        return None
    return GridIndex(origin=origin, cell=cell, nx=nx, ny=ny, table=table.view(b, ncell + 1, -1), reach=reach,
                     lists=True)


def _group_table(group: Tensor, value: Tensor, rows: int, limit: int | None = None) -> Tensor | None:
    """values [P] int64 listed by their group [P] (< rows) -> [rows, M] table, -1 padded, each group's
    values in their given order (M = the largest group, >= 1); None if rows x M would exceed ``limit``."""
    order = torch.argsort(group, stable=True)
    g_sorted = group[order]
    _, counts = torch.unique_consecutive(g_sorted, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(g_sorted.numel(), device=group.device) - starts.repeat_interleave(counts)
    m = max(1, int(rank.max()) + 1) if rank.numel() else 1
    if limit is not None and rows * m > limit:
        return None
    table = torch.full((rows, m), -1, dtype=torch.long, device=group.device)
    table[g_sorted, rank] = value[order]
    return table


def _bucket(key_xy: Tensor, key_valid: Tensor, origin: Tensor, cell: float) -> GridIndex:
    """The valid keys in square cells of ``cell`` metres from ``origin`` [B, 2] (covering every valid
    key): a GridIndex whose rows hold each cell's own keys (searches of radius <= ``cell``)."""
    b, n = key_valid.shape
    ij = ((key_xy - origin.unsqueeze(1)) / cell).floor().long()
    big = torch.where(key_valid.unsqueeze(-1), ij, torch.zeros_like(ij)).amax((0, 1)) + 1
    nx, ny = int(big[0]), int(big[1])
    ncell = nx * ny
    cid = ij[..., 0].clamp(0, nx - 1) * ny + ij[..., 1].clamp(0, ny - 1)
    group = (torch.arange(b, device=cid.device).unsqueeze(1) * (ncell + 1) + cid)[key_valid]
    keys = torch.arange(n, device=cid.device).expand(b, n)[key_valid]
    table = _group_table(group, keys, b * (ncell + 1))
    assert table is not None
    return GridIndex(origin=origin, cell=cell, nx=nx, ny=ny, table=table.view(b, ncell + 1, -1), reach=cell,
                     lists=False)


def grid_candidates(grid: GridIndex, query_xy: Tensor) -> Tensor:
    """Candidate keys of each query: query_xy [B, Q, 2] -> [B, Q, C] key indices, -1 = none: its
    cell's list (C = M), or for buckets the keys of the 3 x 3 cells around its cell (C = 9 M)."""
    b, q = query_xy.shape[:2]
    ij = ((query_xy - grid.origin.unsqueeze(1)) / grid.cell).floor().long()  # [B, Q, 2]
    if not grid.lists:
        d = torch.tensor([-1, 0, 1], device=ij.device)
        ix, iy = ij[..., 0:1] + d.repeat_interleave(3), ij[..., 1:2] + d.repeat(3)  # [B, Q, 9]
    else:
        ix, iy = ij[..., 0], ij[..., 1]
    ok = (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
    ncell = grid.nx * grid.ny
    cid = torch.where(ok, ix * grid.ny + iy, torch.full_like(ix, ncell))  # empty row when outside
    m = grid.table.shape[-1]
    flat = grid.table.reshape(-1, m)
    offs = torch.arange(b, device=cid.device).view(b, *([1] * (cid.dim() - 1))) * (ncell + 1)
    return flat.index_select(0, (cid + offs).flatten()).reshape(b, q, -1)


def grid_radius_neighbors(query_xy: Tensor, key_xy: Tensor, grid: GridIndex, radius: float,
                          max_neighbors: int, *, query_valid: Tensor, key_valid: Tensor,
                          exclude_self: bool = False) -> tuple[Tensor, Tensor]:
    """``attention.radius_neighbors`` through a ``GridIndex`` of the keys (built with a radius
    >= ``radius``). Same arguments and result: idx, mask [B, Q, n], nearest first, trimmed."""
    if radius > grid.reach:
        raise ValueError(f"grid_radius_neighbors: radius {radius} exceeds the grid's reach {grid.reach}")
    b, q = query_xy.shape[:2]
    c = grid.table.shape[-1] * (1 if grid.lists else 9)
    n = min(max_neighbors, c)
    chunk = max(1, _CHUNK_ELEMENTS // max(1, b * c))
    idx_parts, mask_parts = [], []
    key_x, key_y = key_xy[..., 0].reshape(-1), key_xy[..., 1].reshape(-1)  # per coordinate: no [.., 2] reductions
    offs = torch.arange(b, device=key_xy.device).view(b, 1, 1) * key_xy.shape[1]
    flat_valid = key_valid.reshape(-1)
    for start in range(0, q, chunk):
        qs = query_xy[:, start:start + chunk]
        cand = grid_candidates(grid, qs)  # [B, c_q, C]
        has = cand >= 0
        gidx = (cand.clamp(min=0) + offs).flatten()
        dx = key_x.index_select(0, gidx).view(cand.shape) - qs[..., 0:1]
        dy = key_y.index_select(0, gidx).view(cand.shape) - qs[..., 1:2]
        d2 = dx * dx + dy * dy  # as the full search rounds it (no fused multiply-add)
        bad = ~(has & flat_valid.index_select(0, gidx).reshape(cand.shape)
                & query_valid[:, start:start + chunk].unsqueeze(2)) | (d2 > radius * radius)
        if exclude_self:
            rows = torch.arange(start, start + qs.shape[1], device=d2.device).view(1, -1, 1)
            bad = bad | (cand == rows)
        val, pos = tie_broken(d2.masked_fill(bad, float("inf")), cand.clamp(min=0)).topk(
            n, dim=-1, largest=False, sorted=True)
        ok = val < EXCLUDED_KEY
        idx_parts.append(cand.gather(-1, pos).masked_fill(~ok, 0))
        mask_parts.append(ok)
    idx, mask = torch.cat(idx_parts, 1), torch.cat(mask_parts, 1)
    used = max(1, int(mask.sum(-1).max())) if mask.numel() else 1
    return idx[..., :used], mask[..., :used]


GRID_MIN_KEYS = 512  # below this many keys per scene the full search is as fast


def maybe_grid(key_xy: Tensor, key_valid: Tensor, radius: float, *, lists: bool) -> GridIndex | None:
    """A ``GridIndex`` (``build_grid``, candidate lists or plain buckets as ``lists`` says) when the
    scenes have enough keys for it to pay off, else None."""
    return build_grid(key_xy, key_valid, radius, lists=lists) if key_xy.shape[1] >= GRID_MIN_KEYS else None


def search_neighbors(query_xy: Tensor, key_xy: Tensor, radius: float, max_neighbors: int, *,
                     query_valid: Tensor, key_valid: Tensor, grid: GridIndex | None = None,
                     exclude_self: bool = False) -> tuple[Tensor, Tensor]:
    """``radius_neighbors`` through ``grid`` when one is given, else the full search."""
    if grid is None:
        return radius_neighbors(query_xy, key_xy, radius, max_neighbors, query_valid=query_valid,
                                key_valid=key_valid, exclude_self=exclude_self)
    return grid_radius_neighbors(query_xy, key_xy, grid, radius, max_neighbors, query_valid=query_valid,
                                 key_valid=key_valid, exclude_self=exclude_self)
