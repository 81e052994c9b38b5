"""Progress along a route polyline: arc length of the projection of positions onto the route.

route [P, 2] (or batched [..., P, 2] broadcastable with the queries' leading dims) is a polyline
in the scene frame; positions are projected on the nearest route segment. Metres.
"""

from __future__ import annotations

import torch
from torch import Tensor


def project_on_route(xy: Tensor, route: Tensor) -> tuple[Tensor, Tensor]:
    """xy [..., 2], route [P, 2] (P >= 2) -> (arc length s [...] of the nearest point on the
    route, signed lateral offset [...] (> 0 left of the route direction))."""
    if route.shape[-2] < 2:
        raise ValueError(f"route needs at least 2 points, got {route.shape[-2]}")
    start, end = route[..., :-1, :], route[..., 1:, :]
    seg = end - start  # [S, 2]
    seg_len = torch.linalg.vector_norm(seg, dim=-1)
    cum = torch.cat([torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)], -1)
    rel = xy[..., None, :] - start  # [..., S, 2]
    den = (seg * seg).sum(-1).clamp(min=1e-12)
    t = ((rel * seg).sum(-1) / den).clamp(0.0, 1.0)
    dist = torch.linalg.vector_norm(rel - seg * t[..., None], dim=-1)
    best = dist.argmin(-1, keepdim=True)
    s = (cum[..., :-1] + t * seg_len).gather(-1, best)[..., 0]
    cross = seg[..., 0] * rel[..., 1] - seg[..., 1] * rel[..., 0]
    side = torch.sign(cross.gather(-1, best)[..., 0])
    return s, side * dist.gather(-1, best)[..., 0]


def route_progress(traj: Tensor, route: Tensor, valid: Tensor | None = None) -> Tensor:
    """Progress made along the route: s(last valid step) - s(first valid step).

    traj [..., T, 2], route [P, 2], valid [..., T] (None: all valid) -> [...] metres (0 when
    fewer than one valid step)."""
    s, _ = project_on_route(traj, route)
    if valid is None:
        return s[..., -1] - s[..., 0]
    t = torch.arange(traj.shape[-2], device=traj.device)
    first = torch.where(valid, t, traj.shape[-2]).amin(-1).clamp(max=traj.shape[-2] - 1)
    last = torch.where(valid, t, -1).amax(-1).clamp(min=0)
    out = s.gather(-1, last[..., None])[..., 0] - s.gather(-1, first[..., None])[..., 0]
    return torch.where(valid.any(-1), out, torch.zeros_like(out))
