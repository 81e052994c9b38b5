"""Uniform-grid bucketing of keys for radius-neighbour search in large scenes.

A full search compares every query with every key ([Q, N] distances per scene: 3,000 map segments
per agent per step in a WOMD scene). With keys bucketed into square cells of side >= the radius,
the keys within the radius of a query all lie in the 3 x 3 cells around the query's cell, so each
query looks at ``9 * M`` candidates (M = most keys in one cell) instead of N. The result is the
same set of neighbours as the full search (``attention.radius_neighbors``), nearest first.

Shapes: B scenes, N keys, Q queries, M keys per cell (padded), C = 9 * M candidates per query.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.model.attention import EXCLUDED_KEY, radius_neighbors, tie_broken

MAX_CELLS = 1 << 20  # per scene; a wider key spread falls back to the full search
_SLACK = 1.001  # cells a hair wider than the radius: float rounding never hides a neighbour
_CHUNK_ELEMENTS = 1 << 22  # candidate entries per chunk of queries


@dataclass(frozen=True)
class GridIndex:
    """Keys of B scenes bucketed in cells of ``cell`` metres (same cell layout for every scene)."""

    origin: Tensor  # [B, 2] corner of cell (0, 0) per scene, metres
    cell: float
    nx: int
    ny: int
    table: Tensor  # [B, nx * ny + 1, M] int64 key indices per cell, -1 = padding; the last row is empty

    def repeat_interleave(self, g: int) -> GridIndex:
        """The grid of B scenes as B*G rows (each scene's grid g times in a row)."""
        if g == 1:
            return self
        return GridIndex(origin=self.origin.repeat_interleave(g, 0), cell=self.cell, nx=self.nx, ny=self.ny,
                         table=self.table.repeat_interleave(g, 0))


def build_grid(key_xy: Tensor, key_valid: Tensor, radius: float) -> GridIndex | None:
    """Bucket the valid keys [B, N, 2] (mask [B, N]) for searches of radius <= ``radius``.
    None when there are no valid keys or the grid would exceed ``MAX_CELLS`` cells."""
    if not bool(key_valid.any()):
        return None
    cell = float(radius) * _SLACK
    big = torch.finfo(key_xy.dtype).max
    lo = torch.where(key_valid.unsqueeze(-1), key_xy, key_xy.new_tensor(big)).amin(1)  # [B, 2]
    hi = torch.where(key_valid.unsqueeze(-1), key_xy, key_xy.new_tensor(-big)).amax(1)
    lo = torch.where(torch.isfinite(lo) & (lo < big), lo, torch.zeros_like(lo))
    span = ((hi - lo).clamp(min=0) / cell).floor().long().amax(0) + 1  # [2]
    nx, ny = int(span[0]), int(span[1])
    if nx * ny > MAX_CELLS:
        return None
    b, n = key_valid.shape
    ncell = nx * ny
    ij = ((key_xy - lo.unsqueeze(1)) / cell).floor().long()
    cid = (ij[..., 0].clamp(0, nx - 1) * ny + ij[..., 1].clamp(0, ny - 1)).masked_fill(~key_valid, ncell)
    group = (torch.arange(b, device=cid.device).unsqueeze(1) * (ncell + 1) + cid).flatten()  # [B*N]
    order = torch.argsort(group, stable=True)
    g_sorted = group[order]
    _, counts = torch.unique_consecutive(g_sorted, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(g_sorted.numel(), device=cid.device) - starts.repeat_interleave(counts)
    real = cid.flatten()[order] < ncell
    m = max(1, int(rank[real].max()) + 1) if bool(real.any()) else 1
    table = torch.full((b * (ncell + 1), m), -1, dtype=torch.long, device=cid.device)
    keys = (order % n)[real]
    table[g_sorted[real], rank[real]] = keys
    return GridIndex(origin=lo, cell=cell, nx=nx, ny=ny, table=table.reshape(b, ncell + 1, m))


def grid_candidates(grid: GridIndex, query_xy: Tensor) -> Tensor:
    """Candidate keys of each query: query_xy [B, Q, 2] -> [B, Q, C] key indices, -1 = none."""
    b, q = query_xy.shape[:2]
    ij = ((query_xy - grid.origin.unsqueeze(1)) / grid.cell).floor().long()  # [B, Q, 2]
    d = torch.tensor([-1, 0, 1], device=ij.device)
    ix = ij[..., 0:1] + d.repeat_interleave(3)  # [B, Q, 9]
    iy = ij[..., 1:2] + d.repeat(3)
    ok = (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
    ncell = grid.nx * grid.ny
    cid = torch.where(ok, ix * grid.ny + iy, torch.full_like(ix, ncell))  # empty row when outside
    m = grid.table.shape[-1]
    flat = grid.table.reshape(-1, m)
    offs = torch.arange(b, device=cid.device).view(b, 1, 1) * (ncell + 1)
    return flat.index_select(0, (cid + offs).flatten()).reshape(b, q, 9 * m)


def grid_radius_neighbors(query_xy: Tensor, key_xy: Tensor, grid: GridIndex, radius: float,
                          max_neighbors: int, *, query_valid: Tensor, key_valid: Tensor,
                          exclude_self: bool = False) -> tuple[Tensor, Tensor]:
    """``attention.radius_neighbors`` through a ``GridIndex`` of the keys (built with a radius
    >= ``radius``). Same arguments and result: idx, mask [B, Q, n], nearest first, trimmed."""
    if radius > grid.cell:
        raise ValueError(f"grid_radius_neighbors: radius {radius} exceeds the grid cell {grid.cell}")
    b, q = query_xy.shape[:2]
    c = 9 * grid.table.shape[-1]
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


def maybe_grid(key_xy: Tensor, key_valid: Tensor, radius: float) -> GridIndex | None:
    """A ``GridIndex`` when the scenes have enough keys for it to pay off, else None."""
    return build_grid(key_xy, key_valid, radius) if key_xy.shape[1] >= GRID_MIN_KEYS else None


def search_neighbors(query_xy: Tensor, key_xy: Tensor, radius: float, max_neighbors: int, *,
                     query_valid: Tensor, key_valid: Tensor, grid: GridIndex | None = None,
                     exclude_self: bool = False) -> tuple[Tensor, Tensor]:
    """``radius_neighbors`` through ``grid`` when one is given, else the full search."""
    if grid is None:
        return radius_neighbors(query_xy, key_xy, radius, max_neighbors, query_valid=query_valid,
                                key_valid=key_valid, exclude_self=exclude_self)
    return grid_radius_neighbors(query_xy, key_xy, grid, radius, max_neighbors, query_valid=query_valid,
                                 key_valid=key_valid, exclude_self=exclude_self)
