"""WOSAC interaction features: distance to the nearest object and time to collision.

Shapes: R rollouts, E evaluated objects, N simulated objects (the evaluated ones included, at
positions ``eval_pos``), T steps. Scene frame, metres, radians, seconds. Batched over rollouts,
objects and steps. The distance uses a bounding-circle broad phase and the official Minkowski
construction for the exact part; ``max_pairs`` bounds the TTC memory by chunking rollouts.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from grbo.sim.collision import WOSAC_CORNER_ROUNDING

LARGE = 1e10
MAX_TTC = 5.0
MAX_HEADING_DIFF = math.radians(75.0)
MAX_HEADING_DIFF_SMALL_OVERLAP = math.radians(10.0)
SMALL_OVERLAP = 0.5


def distance_to_nearest_object(
    xy: Tensor, heading: Tensor, size: Tensor, valid: Tensor, eval_pos: Tensor, k: int = 6
) -> Tensor:
    """Signed distance from each evaluated object to the nearest other valid object.

    xy [R, N, T, 2], heading [R, N, T], size [N, 2] (length, width), valid [R, N, T] bool,
    eval_pos [E] int64 -> [R, E, T] m (rounded-corner boxes, < 0 means overlap; 1e10 where the
    evaluated object is invalid or no other object is valid).

    Broad phase: the exact (Minkowski) distance is evaluated for the ``k`` objects with the
    smallest bounding-circle lower bound; rows where another object could still be nearer are
    redone over all objects, so the result equals the all-pairs minimum.
    """
    r, n, t = heading.shape
    dev = xy.device
    shrink = torch.minimum(size[:, 0], size[:, 1]) * WOSAC_CORNER_ROUNDING / 2.0  # [N]
    core = size - 2.0 * shrink[:, None]
    radius = torch.linalg.vector_norm(size, dim=-1) / 2  # contains the rounded box
    corners = _ccw_corners(xy, heading, core)  # [R, N, T, 4, 2]
    ok = valid[:, eval_pos, None] & valid[:, None]  # [R, E, N, T]
    ok = ok & (eval_pos[:, None] != torch.arange(n, device=dev))[None, :, :, None]
    centre = torch.linalg.vector_norm(xy[:, eval_pos, None] - xy[:, None], dim=-1)  # [R, E, N, T]
    lb = centre - radius[eval_pos, None, None] - radius[None, :, None]
    lb = torch.where(ok, lb, torch.full_like(lb, 2 * LARGE)).permute(0, 1, 3, 2).reshape(-1, n)
    kk = min(k, n)
    vals, cand = torch.topk(lb, min(kk + 1, n), dim=1, largest=False)  # rows: (r, e, t)
    rr, ee, tt = (
        x.reshape(-1)
        for x in torch.meshgrid(
            torch.arange(r, device=dev),
            torch.arange(eval_pos.numel(), device=dev),
            torch.arange(t, device=dev),
            indexing="ij",
        )
    )
    best = _pair_distance(corners, shrink, eval_pos, ok, rr, ee, tt, cand[:, :kk])
    if n > kk:
        redo = (~(best < vals[:, kk])).nonzero()[:, 0]
        if redo.numel():
            every = torch.arange(n, device=dev).expand(redo.numel(), -1)
            best[redo] = _pair_distance(corners, shrink, eval_pos, ok, rr[redo], ee[redo], tt[redo], every)
    return best.reshape(r, eval_pos.numel(), t)


def _pair_distance(
    corners: Tensor,
    shrink: Tensor,
    eval_pos: Tensor,
    ok: Tensor,
    rr: Tensor,
    ee: Tensor,
    tt: Tensor,
    others: Tensor,
) -> Tensor:
    """Min over ``others [M, K]`` of the rounded-box distance for rows (rr, ee, tt) [M] -> [M]."""
    ego = eval_pos[ee]
    ca = corners[rr, ego, tt][:, None].expand(-1, others.shape[1], -1, -1)  # [M, K, 4, 2]
    cb = corners[rr[:, None], others, tt[:, None]]
    d = _origin_to_polygon(_minkowski_sum(ca, -cb)) - shrink[ego][:, None] - shrink[others]
    d = torch.where(ok[rr[:, None], ee[:, None], others, tt[:, None]], d, torch.full_like(d, LARGE))
    return d.amin(1)


def _ccw_corners(xy: Tensor, heading: Tensor, size: Tensor) -> Tensor:
    """Corners front-left, rear-left, rear-right, front-right (counter-clockwise), computed like
    the official box utilities. xy [R, N, T, 2], heading [R, N, T], size [N, 2] -> [R, N, T, 4, 2]."""
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], device=xy.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], device=xy.device)
    lx = (size[:, 0] * 0.5)[None, :, None, None] * sx
    ly = (size[:, 1] * 0.5)[None, :, None, None] * sy
    return torch.stack([c * lx - s * ly + xy[..., 0:1], s * lx + c * ly + xy[..., 1:2]], -1)


def _downmost_edge(box: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the lowest-y vertex [..., 1] and the unit direction of the edge leaving it [..., 2]."""
    idx = box[..., 1].argmin(-1, keepdim=True)
    start = box.gather(-2, idx[..., None].expand(*idx.shape, 2))[..., 0, :]
    end = box.gather(-2, ((idx + 1) % 4)[..., None].expand(*idx.shape, 2))[..., 0, :]
    edge = end - start
    return idx, edge / torch.linalg.vector_norm(edge, dim=-1, keepdim=True)


_ORDER_1 = (0, 0, 1, 1, 2, 2, 3, 3)
_ORDER_2 = (0, 1, 1, 2, 2, 3, 3, 0)


def _minkowski_sum(box1: Tensor, box2: Tensor) -> Tensor:
    """Minkowski sum of two counter-clockwise boxes [..., 4, 2] -> octagon [..., 8, 2], merging
    the edges from the lowest vertices as the official code does (same vertex order)."""
    i1, d1 = _downmost_edge(box1)
    i2, d2 = _downmost_edge(box2)
    cond = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0] >= 0.0)[..., None]
    o1 = torch.tensor(_ORDER_1, device=box1.device)
    o2 = torch.tensor(_ORDER_2, device=box1.device)
    idx1 = (torch.where(cond, o2, o1) + i1) % 4
    idx2 = (torch.where(cond, o1, o2) + i2) % 4
    p1 = box1.gather(-2, idx1[..., None].expand(*idx1.shape, 2))
    p2 = box2.gather(-2, idx2[..., None].expand(*idx2.shape, 2))
    return p1 + p2


def _origin_to_polygon(poly: Tensor) -> Tensor:
    """Signed distance from the origin to convex counter-clockwise polygons [..., K, 2] -> [...]
    (negative inside): nearest vertex or perpendicular edge distance."""
    edge = torch.roll(poly, -1, -2) - poly
    length = torch.linalg.vector_norm(edge, dim=-1)
    tangent = edge / length[..., None]
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], -1)
    to_query = -poly
    perp = (-normal * to_query).sum(-1)
    inside = (perp <= 0).all(-1)
    along = (tangent * to_query).sum(-1) / length
    on_edge = (along >= 0.0) & (along <= 1.0)
    edge_d = torch.where(on_edge, perp.abs(), torch.full_like(perp, float("inf")))
    dist = torch.cat([edge_d, torch.linalg.vector_norm(to_query, dim=-1)], -1).amin(-1)
    return torch.where(inside, -dist, dist)


def _following(long_dist: Tensor, lat_overlap: Tensor, yaw_diff: Tensor) -> Tensor:
    ok = (long_dist > 0.0) & (yaw_diff <= MAX_HEADING_DIFF) & (lat_overlap < 0.0)
    return ok & ((lat_overlap < -SMALL_OVERLAP) | (yaw_diff <= MAX_HEADING_DIFF_SMALL_OVERLAP))


def time_to_collision(
    xy: Tensor,
    heading: Tensor,
    size: Tensor,
    speed: Tensor,
    valid: Tensor,
    eval_pos: Tensor,
    max_pairs: int = 1 << 21,
) -> Tensor:
    """WOSAC time to collision with the object ahead, at constant speeds.

    xy [R, N, T, 2], heading [R, N, T], size [N, 2], speed [R, N, T] (m/s, may be NaN),
    valid [R, N, T], eval_pos [E] -> [R, E, T] s in [0, 5]. The object ahead is the valid one
    with the smallest longitudinal gap among those in the ego's lane-following corridor
    (aligned within 75 deg, or 10 deg for a lateral overlap under 0.5 m); 5 s when there is
    none, when the ego is not closing in, or beyond 5 s. The heading difference is not wrapped
    (as in the official code).
    """
    r, n, t = heading.shape
    e = eval_pos.numel()
    step = max(1, max_pairs // max(1, e * n * t))
    out = []
    for lo in range(0, r, step):
        sl = slice(lo, lo + step)
        out.append(_ttc_chunk(xy[sl], heading[sl], size, speed[sl], valid[sl], eval_pos))
    return torch.cat(out, 0)


def _ttc_chunk(
    xy: Tensor, heading: Tensor, size: Tensor, speed: Tensor, valid: Tensor, eval_pos: Tensor
) -> Tensor:
    ego_xy, ego_yaw = xy[:, eval_pos, None], heading[:, eval_pos, None]  # [r, E, 1, T, ...]
    ego_len, ego_wid = size[eval_pos, 0][None, :, None, None], size[eval_pos, 1][None, :, None, None]
    yaw_diff = (heading[:, None] - ego_yaw).abs()  # [r, E, N, T]
    cos_d, sin_d = torch.cos(yaw_diff).abs(), torch.sin(yaw_diff).abs()
    half_l, half_w = (size[:, 0] / 2.0)[None, None, :, None], (size[:, 1] / 2.0)[None, None, :, None]
    long_off = half_l * cos_d + half_w * sin_d
    lat_off = half_l * sin_d + half_w * cos_d
    rel = xy[:, None] - ego_xy  # [r, E, N, T, 2]
    c, s = torch.cos(-ego_yaw), torch.sin(-ego_yaw)
    rel_x = c * rel[..., 0] - s * rel[..., 1]
    rel_y = s * rel[..., 0] + c * rel[..., 1]
    long_dist = rel_x - ego_len / 2.0 - long_off
    lat_overlap = rel_y.abs() - ego_wid / 2.0 - lat_off
    ok = valid[:, None] & _following(long_dist, lat_overlap, yaw_diff)
    masked = long_dist + (1.0 - ok.float()) * LARGE
    ahead = masked.argmin(2, keepdim=True)  # [r, E, 1, T], first minimum
    gap = masked.gather(2, ahead)[:, :, 0]
    ahead_speed = speed[:, None].expand_as(masked).gather(2, ahead)[:, :, 0]
    rel_speed = speed[:, eval_pos] - ahead_speed
    ttc = (gap / torch.where(rel_speed > 0, rel_speed, 1.0)).clamp(max=MAX_TTC)
    return torch.where(rel_speed > 0.0, ttc, torch.full_like(ttc, MAX_TTC))
