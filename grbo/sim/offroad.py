"""Signed distance of box corners to the road edges, as WOSAC defines it.

Road edges are polylines wound so that the road lies on their left (port) side. The signed
distance of a point is the planar distance to the closest edge segment, negative on the road
side and positive off-road; the closest segment is chosen by a 3D distance whose vertical part
is stretched by 3 (so over- and under-passes do not mix). Near segment ends the sign follows
the convexity of the two adjacent segments. A box's distance is that of its most off-road
bottom corner; ``> 0`` means off-road.

Faithfulness to the official code (``map_metric_features``) includes its padding side effects:
the cyclic wrap-around of a closed edge (first and last point within 1 m) is applied only to
polylines as long as the longest one, because the official code pads all polylines to that
length and then reads the neighbours of the padded tensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import MapKind
from grbo.data.scenario import MapPolylines
from grbo.sim.polyline import ChunkIndex, build_chunks, nearest_segment

Z_STRETCH = 3.0
_CYCLIC_TOL_M2 = 1.0
_LARGE = 1e10


@dataclass(frozen=True)
class RoadEdges:
    """Flat road-edge segments (scene frame, float32). S segments; ``prior``/``next`` [S] are the
    neighbouring segment used for the sign at the start/end (the segment itself where none)."""

    start: Tensor  # [S, 3]
    end: Tensor  # [S, 3]
    prior: Tensor  # [S] int64
    next: Tensor  # [S] int64
    index: ChunkIndex

    @property
    def num_segments(self) -> int:
        return self.start.shape[0]

    def to(self, device: torch.device | str) -> RoadEdges:
        ix = self.index
        return RoadEdges(
            self.start.to(device),
            self.end.to(device),
            self.prior.to(device),
            self.next.to(device),
            ChunkIndex(ix.origin.to(device), ix.centre.to(device), ix.radius.to(device), ix.num_segments),
        )


def road_edges_from_polylines(polylines: list[Tensor]) -> RoadEdges:
    """polylines: list of [n_i, 3] float32 point tensors in map order (n_i < 2 are skipped)."""
    kept = [p.float() for p in polylines if p.shape[0] >= 2]
    if not kept:
        raise ValueError("road_edges_from_polylines: no road edge with at least 2 points")
    lmax = max(p.shape[0] for p in kept)
    starts, ends, prior, nxt = [], [], [], []
    offset = 0
    for p in kept:
        n = p.shape[0] - 1
        cyclic = bool(((p[0] - p[-1]) ** 2).sum() < _CYCLIC_TOL_M2) and p.shape[0] == lmax
        j = torch.arange(n) + offset
        pr, nx = j - 1, j + 1
        pr[0] = offset + n - 1 if cyclic else offset
        nx[-1] = offset if cyclic else offset + n - 1
        starts.append(p[:-1])
        ends.append(p[1:])
        prior.append(pr)
        nxt.append(nx)
        offset += n
    start, end = torch.cat(starts), torch.cat(ends)
    stretch = torch.tensor([1.0, 1.0, Z_STRETCH])
    index = build_chunks(
        torch.stack([start * stretch, end * stretch], 1), torch.ones(start.shape[0], dtype=torch.bool)
    )
    return RoadEdges(start, end, torch.cat(prior), torch.cat(nxt), index)


def road_edges_from_map(
    points: Tensor, kind: Tensor, start: Tensor, length: Tensor, valid: Tensor
) -> RoadEdges:
    """From one scene's ``MapPolylines`` fields (no batch dim): points [M, 3], kind/start/length/
    valid [P]. Keeps ``MapKind.ROAD_EDGE`` polylines in map order."""
    sel = (valid & (kind == MapKind.ROAD_EDGE)).nonzero()[:, 0].tolist()
    pts = points.detach().cpu()
    polys = [pts[int(start[i]) : int(start[i]) + int(length[i])] for i in sel]
    return road_edges_from_polylines(polys)


def scene_road_edges(mp: MapPolylines, b: int = 0) -> RoadEdges | None:
    """The road edges of scene ``b`` of a batch's ``MapPolylines``; None when it has no road edge
    with at least 2 points (off-road is then undefined)."""
    try:
        return road_edges_from_map(mp.points[b], mp.kind[b], mp.start[b], mp.length[b], mp.valid[b])
    except ValueError:
        return None


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _segment_terms(q: Tensor, s: Tensor, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """q [..., 3], s/e [..., 3] -> (rel_t, 3D stretched distance, planar distance)."""
    u, v = q - s, e - s
    den = (v[..., :2] * v[..., :2]).sum(-1)
    num = (u[..., :2] * v[..., :2]).sum(-1)
    t = torch.where(den != 0, num / torch.where(den != 0, den, 1.0), 0.0)
    w = u - v * t.clamp(0.0, 1.0)[..., None]
    d2 = torch.linalg.vector_norm(w[..., :2], dim=-1)
    d3 = torch.sqrt(w[..., 0] ** 2 + w[..., 1] ** 2 + (w[..., 2] * Z_STRETCH) ** 2)
    return t, d3, d2


def signed_distance_to_road_edges(points: Tensor, edges: RoadEdges, group: int = 1) -> Tensor:
    """WOSAC signed distance of points [..., 3] (scene frame, m) to the road edges -> [...]
    (negative on the road, positive off-road). ``group``: the flattened points come in runs of
    this many close neighbours (4 box corners), which share the broad-phase search."""
    shape = points.shape[:-1]
    q = points.reshape(-1, 3).float()
    stretch = torch.tensor([1.0, 1.0, Z_STRETCH], device=q.device)

    sx, sy, sz = edges.start.unbind(-1)
    vx, vy, vz = (edges.end - edges.start).unbind(-1)
    den = vx * vx + vy * vy

    def dist3(qb: Tensor, seg: Tensor) -> Tensor:
        # Same arithmetic as _segment_terms, component-wise (no size-3 reductions).
        ux, uy, uz = qb[:, 0:1] - sx[seg], qb[:, 1:2] - sy[seg], qb[:, 2:3] - sz[seg]
        a, b, c, dd = vx[seg], vy[seg], vz[seg], den[seg]
        t = torch.where(dd != 0, (ux * a + uy * b) / torch.where(dd != 0, dd, 1.0), 0.0).clamp(0.0, 1.0)
        wx, wy, wz = ux - a * t, uy - b * t, (uz - c * t) * Z_STRETCH
        return torch.sqrt(wx * wx + wy * wy + wz * wz)

    best = nearest_segment(q, q * stretch, edges.index, dist3, group=group)
    t, _, d2 = _segment_terms(q, edges.start[best], edges.end[best])

    def side(j: Tensor) -> Tensor:
        s, e = edges.start[j], edges.end[j]
        return torch.sign(_cross(q[:, :2] - s[:, :2], e[:, :2] - s[:, :2]))

    pj, nj = edges.prior[best], edges.next[best]
    v = (edges.end[best] - edges.start[best])[:, :2]
    n, n_prior, n_next = side(best), side(pj), side(nj)
    convex_before = _cross((edges.end[pj] - edges.start[pj])[:, :2], v) > 0
    convex_after = _cross(v, (edges.end[nj] - edges.start[nj])[:, :2]) > 0
    before = torch.where(convex_before, torch.maximum(n, n_prior), torch.minimum(n, n_prior))
    after = torch.where(convex_after, torch.maximum(n, n_next), torch.minimum(n, n_next))
    sign = torch.where(t < 0, before, torch.where(t > 1, after, n))
    return (sign * d2).reshape(shape)


def bottom_corners(xyz: Tensor, heading: Tensor, size: Tensor) -> Tensor:
    """Bottom corners of upright boxes, computed as WOSAC's box utilities do.

    xyz [..., 3] centre, heading [...], size [..., 3] (length, width, height), broadcastable
    -> [..., 4, 3] (front-left, rear-left, rear-right, front-right; z = centre - height / 2).
    """
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    l2, w2, h2 = (size[..., 0] * 0.5)[..., None], (size[..., 1] * 0.5)[..., None], size[..., 2] * 0.5
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], device=xyz.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], device=xyz.device)
    lx, ly = l2 * sx, w2 * sy
    x = c * lx - s * ly + xyz[..., 0:1]
    y = s * lx + c * ly + xyz[..., 1:2]
    z = (xyz[..., 2] - h2)[..., None].expand_as(x)
    return torch.stack([x, y, z], -1)


def box_distance_to_road_edge(
    xyz: Tensor, heading: Tensor, size: Tensor, edges: RoadEdges, valid: Tensor | None = None
) -> Tensor:
    """Signed distance of the most off-road bottom corner. xyz [..., 3], heading [...],
    size [..., 3] -> [...] m; ``-1e10`` where ``valid`` is False (WOSAC's fill value)."""
    corners = bottom_corners(xyz, heading, size)
    dist = signed_distance_to_road_edges(corners, edges, group=4).amax(-1)
    return dist if valid is None else torch.where(valid, dist, torch.full_like(dist, -_LARGE))


def is_offroad(distance: Tensor) -> Tensor:
    """Off-road indication from ``box_distance_to_road_edge``: distance > 0."""
    return distance > 0.0
