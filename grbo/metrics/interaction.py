"""WOSAC interaction features: distance to the nearest object and time to collision.

Shapes: R rollouts, E evaluated objects, N simulated objects (the evaluated ones included, at
positions ``eval_pos``), T steps. Scene frame, metres, radians, seconds. Batched over rollouts,
objects and steps; ``max_pairs`` bounds the memory by processing rollouts in chunks.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from grbo.sim.collision import WOSAC_CORNER_ROUNDING, corner_signed_distance
from grbo.geometry import box_corners

LARGE = 1e10
MAX_TTC = 5.0
MAX_HEADING_DIFF = math.radians(75.0)
MAX_HEADING_DIFF_SMALL_OVERLAP = math.radians(10.0)
SMALL_OVERLAP = 0.5


def distance_to_nearest_object(xy: Tensor, heading: Tensor, size: Tensor, valid: Tensor,
                               eval_pos: Tensor, max_pairs: int = 1 << 21) -> Tensor:
    """Signed distance from each evaluated object to the nearest other valid object.

    xy [R, N, T, 2], heading [R, N, T], size [N, 2] (length, width), valid [R, N, T] bool,
    eval_pos [E] int64 -> [R, E, T] m (rounded-corner boxes, < 0 means overlap; 1e10 where the
    evaluated object is invalid or no other object is valid).
    """
    r, n, t = heading.shape
    shrink = torch.minimum(size[:, 0], size[:, 1]) * WOSAC_CORNER_ROUNDING / 2.0  # [N]
    core = size - 2.0 * shrink[:, None]
    corners = box_corners(xy, heading, core[:, None, 0], core[:, None, 1])  # [R, N, T, 4, 2]
    e = eval_pos.numel()
    step = max(1, max_pairs // max(1, e * n * t))
    out = []
    for lo in range(0, r, step):
        sl = slice(lo, lo + step)
        ca, cb = corners[sl][:, eval_pos, None], corners[sl][:, None]  # [r, E, 1, ...], [r, 1, N, ...]
        d = corner_signed_distance(ca, xy[sl][:, eval_pos, None], heading[sl][:, eval_pos, None],
                                   core[eval_pos, None, None, :], cb, xy[sl][:, None],
                                   heading[sl][:, None], core[None, :, None, :])  # [r, E, N, T]
        d = d - shrink[eval_pos, None, None] - shrink[None, :, None]
        ok = valid[sl][:, eval_pos, None] & valid[sl][:, None]
        ok = ok & (eval_pos[:, None] != torch.arange(n, device=xy.device))[None, :, :, None]
        out.append(torch.where(ok, d, torch.full_like(d, LARGE)).amin(2))
    return torch.cat(out, 0)


def _following(long_dist: Tensor, lat_overlap: Tensor, yaw_diff: Tensor) -> Tensor:
    ok = (long_dist > 0.0) & (yaw_diff <= MAX_HEADING_DIFF) & (lat_overlap < 0.0)
    return ok & ((lat_overlap < -SMALL_OVERLAP) | (yaw_diff <= MAX_HEADING_DIFF_SMALL_OVERLAP))


def time_to_collision(xy: Tensor, heading: Tensor, size: Tensor, speed: Tensor, valid: Tensor,
                      eval_pos: Tensor, max_pairs: int = 1 << 21) -> Tensor:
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


def _ttc_chunk(xy: Tensor, heading: Tensor, size: Tensor, speed: Tensor, valid: Tensor,
               eval_pos: Tensor) -> Tensor:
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
    ttc = torch.minimum(gap / torch.where(rel_speed > 0, rel_speed, 1.0), torch.tensor(MAX_TTC))
    return torch.where(rel_speed > 0.0, ttc, torch.full_like(ttc, MAX_TTC))
