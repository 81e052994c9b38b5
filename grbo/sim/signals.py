"""Traffic-light (red-light) violations, as WOSAC defines them.

An object violates a red light at step t when the surface-street lane nearest to it at t is
controlled by a signal that is red at t (``ARROW_STOP`` or ``STOP``) and the object crosses the
signal's stop point between t-1 and t, measured along the lane segment nearest to the stop point.

For faithfulness to the official code (``traffic_light_features``) two of its quirks are kept:
the nearest-lane search measures ``|(p - s) + t (e - s)|`` (the projection is added instead of
subtracted), and lanes shorter than the longest surface-street lane carry an extra segment from
their last point to the origin (the zero padding), because the official validity mask checks the
segment start only. ``xy`` etc. are scene-frame metres; time is the 91-step grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import LaneType, MapKind, SignalState
from grbo.sim.polyline import ChunkIndex, build_chunks, nearest_segment


@dataclass(frozen=True)
class TrafficLightMap:
    """Surface-street lane segments plus the signals, prepared for ``red_light_violations``."""

    seg_start: Tensor  # [S, 2] float32
    seg_end: Tensor  # [S, 2]
    seg_lane: Tensor  # [S] int64, row in lane_id
    lane_id: Tensor  # [Lr] int64, ids of the surface-street lanes (>= 2 points), map order
    index: ChunkIndex | None  # None when there is no lane
    stop_start: Tensor  # [T, L, 2] start of the lane segment nearest to each stop point
    stop_dir: Tensor  # [T, L, 2] that segment's end minus start
    stop_t: Tensor  # [T, L] the stop point's relative coordinate along it
    signal_lane_id: Tensor  # [L] int64
    red: Tensor  # [T, L] bool, red and the lane is a known surface-street lane


def _divide_no_nan(a: Tensor, b: Tensor) -> Tensor:
    return torch.where(b != 0, a / torch.where(b != 0, b, torch.ones_like(b)), torch.zeros_like(a))


def _quirk_distance(p: Tensor, s: Tensor, e: Tensor) -> Tensor:
    """The official nearest-lane 'distance' |(p - s) + clip(t) (e - s)| (>= |p - s|)."""
    u, v = p - s, e - s
    t = _divide_no_nan((u * v).sum(-1), (v * v).sum(-1)).clamp(0.0, 1.0)
    return torch.linalg.vector_norm(u + v * t[..., None], dim=-1)


def _padded_lanes(lanes: list[Tensor]) -> tuple[Tensor, Tensor]:
    """lanes: list of [n_i, 2] -> (points [Lr, Lmax, 2] zero-padded, num_points [Lr])."""
    lmax = max(p.shape[0] for p in lanes)
    pts = torch.zeros(len(lanes), lmax, 2)
    for i, p in enumerate(lanes):
        pts[i, : p.shape[0]] = p
    return pts, torch.tensor([p.shape[0] for p in lanes])


def build_traffic_light_map(
    lanes: list[Tensor],
    lane_ids: list[int],
    signal_lane_id: Tensor,
    state: Tensor,
    valid: Tensor,
    stop_point: Tensor,
) -> TrafficLightMap:
    """lanes: surface-street lane polylines [n_i, >= 2] (map order) with their ids; signals:
    lane id [L], state [L, T], valid [L, T], stop_point [L, >= 2] (scene frame)."""
    keep = [i for i, p in enumerate(lanes) if p.shape[0] >= 2]
    lanes = [lanes[i][:, :2].float() for i in keep]
    ids = torch.tensor([int(lane_ids[i]) for i in keep], dtype=torch.long)
    num_t = state.shape[1]
    sig_id = signal_lane_id.long().cpu()
    is_red = ((state == SignalState.ARROW_STOP) | (state == SignalState.STOP)) & valid
    if not lanes:
        z2 = torch.zeros(0, 2)
        return TrafficLightMap(
            z2,
            z2,
            torch.zeros(0, dtype=torch.long),
            ids,
            None,
            torch.zeros(num_t, len(sig_id), 2),
            torch.zeros(num_t, len(sig_id), 2),
            torch.zeros(num_t, len(sig_id)),
            sig_id,
            torch.zeros(num_t, len(sig_id), dtype=torch.bool),
        )
    pts, npts = _padded_lanes(lanes)
    lmax = pts.shape[1]
    # Segment j of lane i is kept when its start is a real point: j <= n_i - 1 (and j <= lmax - 2).
    j = torch.arange(lmax - 1)
    seg_ok = j[None, :] <= (npts[:, None] - 1)
    rows, cols = seg_ok.nonzero(as_tuple=True)
    seg_start, seg_end = pts[rows, cols], pts[rows, cols + 1]
    index = build_chunks(seg_start[:, None, :], torch.ones(len(rows), dtype=torch.bool))
    # Stop points: nearest segment of the signal's own lane (same quirky distance).
    match = sig_id[:, None] == ids[None, :]  # [L, Lr]
    lane_row = match.float().argmax(1)  # row 0 where unknown (masked by `red` below)
    sp = torch.where(valid.cpu()[..., None], stop_point[:, :2].float().cpu()[:, None, :], 0.0)
    sp = sp.transpose(0, 1)  # [T, L, 2], zeros where the signal has no state at t
    lane_pts = pts[lane_row]  # [L, Lmax, 2]
    s_all, e_all = lane_pts[:, :-1], lane_pts[:, 1:]
    d = _quirk_distance(sp[:, :, None, :], s_all[None], e_all[None])  # [T, L, Lmax-1]
    d = torch.where(seg_ok[lane_row][None], d, torch.full_like(d, 1e10))
    col = d.argmin(-1)  # [T, L]
    li = torch.arange(len(sig_id))[None, :].expand(num_t, -1)
    a, b = lane_pts[li, col], lane_pts[li, col + 1]
    stop_dir = b - a
    stop_t = _divide_no_nan(((sp - a) * stop_dir).sum(-1), (stop_dir * stop_dir).sum(-1))
    red = is_red.cpu().transpose(0, 1) & match.any(1)[None, :]
    return TrafficLightMap(seg_start, seg_end, rows, ids, index, a, stop_dir, stop_t, sig_id, red)


def traffic_light_map_from_scenario(scn, b: int = 0) -> TrafficLightMap:  # noqa: ANN001
    """Build from scene ``b`` of a ``Scenario``: surface-street lanes and all signal rows."""
    mp, sig = scn.map, scn.signals
    sel = mp.valid[b] & (mp.kind[b] == MapKind.LANE) & (mp.type[b] == LaneType.SURFACE_STREET)
    idx = sel.nonzero()[:, 0].tolist()
    pts = mp.points[b].detach().cpu()
    lanes = [pts[int(mp.start[b, i]) : int(mp.start[b, i]) + int(mp.length[b, i])] for i in idx]
    ids = [int(mp.feature_id[b, i]) for i in idx]
    m = sig.mask[b].cpu()
    return build_traffic_light_map(
        lanes,
        ids,
        sig.lane_id[b][m].cpu(),
        sig.state[b][m].cpu(),
        sig.valid[b][m].cpu(),
        sig.stop_point[b][m].cpu(),
    )


def nearest_lane_id(xy: Tensor, tl: TrafficLightMap) -> Tensor:
    """Id of the nearest surface-street lane (official quirky metric). xy [..., 2] -> [...]."""
    q = xy.reshape(-1, 2).float()
    seg_start, seg_end = tl.seg_start.to(q.device), tl.seg_end.to(q.device)

    def dist(qb: Tensor, seg: Tensor) -> Tensor:
        return _quirk_distance(qb[:, None], seg_start[seg], seg_end[seg])

    best = nearest_segment(q, q, tl.index, dist)
    return tl.lane_id.to(q.device)[tl.seg_lane.to(q.device)[best]].reshape(xy.shape[:-1])


def red_light_violations(xy: Tensor, valid: Tensor, tl: TrafficLightMap, from_step: int = 1) -> Tensor:
    """Per-step red-light violations. xy [..., T, 2], valid [..., T] on the signals' time grid
    -> [..., T] bool (False before ``from_step``, whose previous step is still used).

    The crossing and red-state tests are cheap, so the nearest-lane search runs only for the
    (object, step) pairs that cross a red stop line; the result equals testing every pair.
    """
    dev = xy.device
    out = torch.zeros(valid.shape, dtype=torch.bool, device=dev)
    if tl.index is None or tl.signal_lane_id.numel() == 0:
        return out
    steps = slice(from_step, xy.shape[-2])
    start, direction = tl.stop_start.to(dev), tl.stop_dir.to(dev)
    rel = _divide_no_nan(
        ((xy[..., None, :] - start) * direction).sum(-1), (direction * direction).sum(-1)
    )  # [..., T, L]
    stop_t = tl.stop_t.to(dev)
    behind, ahead = rel < stop_t, rel > stop_t
    crossed = behind[..., from_step - 1 : -1, :] & ahead[..., from_step:, :]
    cand = valid[..., steps, None] & tl.red.to(dev)[steps] & crossed  # [..., T', L]
    where = cand.any(-1).nonzero(as_tuple=True)
    if where[0].numel() == 0:
        return out
    lane = nearest_lane_id(xy[..., steps, :][where], tl)  # [K]
    match = lane[:, None] == tl.signal_lane_id.to(dev)  # [K, L]
    sub = out[..., steps].clone()
    sub[where] = (cand[where] & match).any(-1)
    out[..., steps] = sub
    return out
