"""Exact nearest-segment search over many polyline segments, with a chunked broad phase.

Segments (scene frame, float32) are grouped into chunks of ``CHUNK`` consecutive segments, each
with a bounding sphere. For each query the ``k`` chunks with the smallest lower bound are
searched exactly; the answer is accepted when it beats the lower bound of every other chunk,
otherwise that query falls back to a search over all segments. The result is therefore the same
as a brute-force argmin (first index on ties), at a fraction of the cost for large maps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

CHUNK = 8
_EPS = 1e-2  # metres of slack between the float32 exact distances and the recentred bounds


@dataclass(frozen=True)
class ChunkIndex:
    """Bounding spheres of consecutive segment chunks. ``centre [C, D]`` (recentred by
    ``origin [D]``), ``radius [C]``; segment s belongs to chunk s // CHUNK; ``num_segments``."""

    origin: Tensor
    centre: Tensor
    radius: Tensor
    num_segments: int


def build_chunks(bound_points: Tensor, valid: Tensor) -> ChunkIndex:
    """bound_points [S, P, D]: points whose hull contains what segment s can be measured to
    (e.g. both endpoints); valid [S]. Invalid segments do not enlarge the spheres."""
    s, p, d = bound_points.shape
    pts = bound_points.double()
    origin = pts[valid].reshape(-1, d).mean(0).float().double() if bool(valid.any()) else pts.new_zeros(d)
    pad = (-s) % CHUNK
    pts = torch.cat([pts - origin, pts.new_zeros(pad, p, d)], 0).reshape(-1, CHUNK * p, d)
    ok = torch.cat([valid, valid.new_zeros(pad)]).reshape(-1, CHUNK, 1).expand(-1, CHUNK, p)
    ok = ok.reshape(ok.shape[0], -1)
    w = ok.double()[..., None]
    centre = (pts * w).sum(1) / w.sum(1).clamp(min=1)
    dist = torch.linalg.vector_norm(pts - centre[:, None], dim=-1).masked_fill(~ok, 0.0)
    radius = dist.amax(1).masked_fill(~ok.any(1), float("-inf"))  # empty chunk: lb = inf
    centre = centre.masked_fill(~ok.any(1)[:, None], 0.0)
    return ChunkIndex(origin.float(), centre.float(), (radius * (1 + 1e-6) + 1e-3).float(), s)


DistFn = Callable[[Tensor, Tensor], Tensor]  # (query [Q, D'], segment ids [Q, M]) -> [Q, M]


def nearest_segment(
    query: Tensor,
    bound_query: Tensor,
    index: ChunkIndex,
    dist_fn: DistFn,
    k: int = 8,
    block: int = 2048,
    group: int = 1,
) -> Tensor:
    """Argmin over all segments of ``dist_fn`` for each query (first index on ties).

    query [Q, D'] is passed to ``dist_fn``; bound_query [Q, D] lives in the space of the chunk
    spheres, where ``dist_fn >= |bound_query - nearest point of the sphere|`` must hold.
    ``group``: runs of this many consecutive queries lie close together (e.g. the 4 corners of
    a box) and share the first candidate search. Returns segment indices [Q] int64.
    """
    if group > 1 and query.shape[0] % group:
        group = 1
    block = max(group, block - block % group)
    out = []
    for lo in range(0, query.shape[0], block):
        sl = slice(lo, lo + block)
        out.append(_nearest_block(query[sl], bound_query[sl], index, dist_fn, k, group))
    if not out:
        return torch.zeros(0, dtype=torch.long, device=query.device)
    return torch.cat(out)


def _nearest_block(
    query: Tensor, bq: Tensor, index: ChunkIndex, dist_fn: DistFn, k: int, group: int
) -> Tensor:
    dev = query.device
    c = index.centre.shape[0]
    centre, radius = index.centre.to(dev), index.radius.to(dev)
    q = bq - index.origin.to(dev)  # float32; the radii carry 1 mm of slack for its rounding
    qg = q.reshape(-1, group, q.shape[-1])
    mid = qg.mean(1)
    spread = torch.linalg.vector_norm(qg - mid[:, None], dim=-1).amax(1) + 1e-3  # [Q / group]
    lb_group = torch.cdist(mid, centre) - radius - spread[:, None]  # lower bound for every member
    kk = min(k, c)
    vals, chunks = torch.topk(lb_group, min(kk + 1, c), dim=1, largest=False)
    vals, chunks = vals.repeat_interleave(group, 0), chunks.repeat_interleave(group, 0)
    best, best_val = _search(query, chunks[:, :kk], index, dist_fn)
    if c <= kk:
        return best
    # Rows whose answer could still be beaten: search every chunk whose own bound is below it.
    todo = (~(best_val + _EPS < vals[:, kk])).nonzero()[:, 0]
    if todo.numel() == 0:
        return best
    lb = torch.cdist(q[todo], centre) - radius  # [K, C]
    need = (lb <= best_val[todo, None] + _EPS).sum(1)
    bucket = torch.ceil(torch.log2(need.clamp(min=1).float())).long()
    for b in bucket.unique().tolist():
        sel = bucket == b
        _, ch = torch.topk(lb[sel], min(c, 2**b), dim=1, largest=False)
        best[todo[sel]] = _search(query[todo[sel]], ch, index, dist_fn)[0]
    return best


def _search(query: Tensor, chunks: Tensor, index: ChunkIndex, dist_fn: DistFn) -> tuple[Tensor, Tensor]:
    """Exact argmin over the segments of the given chunks [Q, K] -> (segment [Q], distance [Q])."""
    cand = chunks.sort(1).values  # ascending chunk order keeps first-index tie breaking
    seg = (cand[:, :, None] * CHUNK + torch.arange(CHUNK, device=query.device)).reshape(cand.shape[0], -1)
    seg = seg.clamp(max=index.num_segments - 1)  # padding slots repeat the last segment
    dist = dist_fn(query, seg)
    arg = dist.argmin(1)  # first minimum
    return seg.gather(1, arg[:, None])[:, 0], dist.gather(1, arg[:, None])[:, 0]
