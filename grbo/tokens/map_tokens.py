"""Map polylines -> fixed-length map segments ("map tokens", reference sections 1.2 and 1.3).

Per polyline: single-point features (stop signs) are skipped; crosswalk-like polygons (crosswalk,
speed bump, driveway) become one polyline along their two long edges, each travelled forward and
back; the last vertex of every feature is dropped and features left with <= 2 points are skipped;
the rest is split wherever two consecutive points are more than 3 m apart, resampled every 0.5 m of
arc length (plus the exact end point) and cut into 5 m segments of 11 points with stride 10
(neighbours share an end point). A leftover tail of >= 3 resampled points (counting the shared
point) gives one more, shorter segment whose ``shape`` repeats its last point up to 11 points.
A segment's position is its first point, its heading the direction of its first interval.

Classes: ``point_type`` (10): lane freeway 0, surface/undefined 1, stop-sign-controlled 2 (not bike
lanes), bike 3; road edge = WOMD edge type + 3 (unknown 3, boundary 4, median 5); road line broken 6,
solid single 7, other 8; crosswalk / speed bump / driveway 9. ``polygon_class`` (4): lane 0, road
edge 1, road line 2, crosswalk-like 3. ``light`` (5, lanes only, signal state at index 10): none 0,
unknown 1, stop 2, go 3, caution 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, LaneType, LinkKind, MapKind, RoadLineType, SignalState
from grbo.data.scenario import Scenario
from grbo.geometry import to_local

SEGMENT_POINTS = 11  # 5 m at 0.5 m spacing
SEGMENT_STRIDE = 10
RESAMPLE_STEP = 0.5  # m
GAP_SPLIT = 3.0  # m
POLYGON_STEP = 1.0  # m, resampling of crosswalk edges
NUM_POINT_TYPES, NUM_POLYGON_CLASSES, NUM_LIGHT_CLASSES = 10, 4, 5

_POLYGON_KINDS = (MapKind.CROSSWALK, MapKind.SPEED_BUMP, MapKind.DRIVEWAY)
_LIGHT_OF_STATE = {  # SignalState -> light class
    SignalState.UNKNOWN: 1, SignalState.ARROW_STOP: 2, SignalState.STOP: 2, SignalState.FLASHING_STOP: 2,
    SignalState.ARROW_GO: 3, SignalState.GO: 3, SignalState.ARROW_CAUTION: 4, SignalState.CAUTION: 4,
    SignalState.FLASHING_CAUTION: 4}
_BROKEN_LINES = (RoadLineType.BROKEN_SINGLE_WHITE, RoadLineType.BROKEN_SINGLE_YELLOW,
                 RoadLineType.BROKEN_DOUBLE_YELLOW)
_SOLID_SINGLE_LINES = (RoadLineType.SOLID_SINGLE_WHITE, RoadLineType.SOLID_SINGLE_YELLOW)


@dataclass(frozen=True)
class MapTokens:
    """Map segments of B scenes, padded to S per scene (valid=False and zeros on padding)."""

    xy: Tensor  # [B, S, 2] float32 segment start, scene frame (m)
    heading: Tensor  # [B, S] float32 direction of the first 0.5 m interval (rad)
    shape: Tensor  # [B, S, 11, 2] float32 resampled points in the segment frame (m)
    point_type: Tensor  # [B, S] int64 in 0..9
    polygon_class: Tensor  # [B, S] int64 in 0..3
    light: Tensor  # [B, S] int64 in 0..4
    valid: Tensor  # [B, S] bool
    polyline: Tensor  # [B, S] int64 source polyline index (-1 on padding)


def feature_classes(scn: Scenario, b: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """Per-polyline (point_type, polygon_class, light) of scene b, each [P] int64."""
    mp, dev = scn.map, scn.device
    kind, typ = mp.kind[b], mp.type[b]
    stop_lane = torch.zeros_like(kind, dtype=torch.bool)
    ln = mp.links[b][mp.link_valid[b] & (mp.links[b][:, 2] == LinkKind.STOP_SIGN_CONTROLS)]
    ln = ln[(ln[:, 1] >= 0) & (ln[:, 1] < len(kind))]
    stop_lane[ln[:, 1]] = True
    lane_pt = torch.where(typ == LaneType.FREEWAY, 0, torch.where(typ == LaneType.BIKE_LANE, 3, 1))
    lane_pt = torch.where(stop_lane & (typ != LaneType.BIKE_LANE), 2, lane_pt)
    line_pt = torch.where(_isin(typ, _BROKEN_LINES), 6, torch.where(_isin(typ, _SOLID_SINGLE_LINES), 7, 8))
    point_type = torch.full_like(kind, 9)
    point_type = torch.where(kind == MapKind.LANE, lane_pt, point_type)
    point_type = torch.where(kind == MapKind.ROAD_EDGE, (typ + 3).clamp(3, 5), point_type)
    point_type = torch.where(kind == MapKind.ROAD_LINE, line_pt, point_type)
    polygon_class = torch.full_like(kind, 3)
    for k, c in ((MapKind.LANE, 0), (MapKind.ROAD_EDGE, 1), (MapKind.ROAD_LINE, 2)):
        polygon_class = torch.where(kind == k, c, polygon_class)
    table = torch.zeros(max(SignalState) + 1, dtype=torch.long, device=dev)
    for s, c in _LIGHT_OF_STATE.items():
        table[int(s)] = c
    sg = scn.signals
    ok = sg.mask[b] & sg.valid[b, :, CURRENT_INDEX] & (sg.lane[b] >= 0) & (sg.lane[b] < len(kind))
    light = torch.zeros_like(kind)
    light[sg.lane[b][ok]] = table[sg.state[b, ok, CURRENT_INDEX].clamp(0, len(table) - 1)]
    light = torch.where(kind == MapKind.LANE, light, torch.zeros_like(light))
    return point_type, polygon_class, light


def _isin(x: Tensor, values: tuple) -> Tensor:
    return torch.isin(x, torch.tensor([int(v) for v in values], device=x.device))


def polygons_to_polylines(points: Tensor, start: Tensor, length: Tensor) -> tuple[Tensor, Tensor]:
    """Crosswalk-like polygons -> polylines, all at once: of 4 roughly evenly spaced vertices, the two
    longer opposite edges, each resampled at 1 m and run forward then back (edge 1, then edge 2).

    points [M, 2] (all polygons' vertices), start [G], length [G] (>= 3) -> (polyline points [N, 2],
    polygon row in 0 .. G-1 of each point [N])."""
    dev = points.device
    corner = start[:, None] + (torch.arange(4, device=dev) * length[:, None]).div(4, rounding_mode="floor")
    q = points[corner]  # [G, 4, 2]
    edge = q.roll(-1, 1) - q  # edges q0q1, q1q2, q2q3, q3q0
    edge_len = edge.norm(dim=-1)  # [G, 4]
    first = (edge_len[:, 1] + edge_len[:, 3] > edge_len[:, 0] + edge_len[:, 2]).long()  # 0 or 1
    sel = torch.stack([first, first + 2], 1)  # [G, 2] the two long edges
    p0 = q.gather(1, sel[..., None].expand(-1, -1, 2))  # [G, 2, 2]
    d = edge.gather(1, sel[..., None].expand(-1, -1, 2))
    m = (torch.ceil(edge_len.gather(1, sel) / POLYGON_STEP).long() + 1).clamp(min=2)  # [G, 2] points per edge
    runs = m.repeat_interleave(2, 1).flatten()  # runs (polygon, edge, forward / back) in order
    run_id = torch.repeat_interleave(torch.arange(len(runs), device=dev), runs)
    k = torch.arange(len(run_id), device=dev) - (torch.cumsum(runs, 0) - runs)[run_id]
    w = k.to(points.dtype) / (runs[run_id] - 1).to(points.dtype)
    w = torch.where(run_id % 2 == 1, 1.0 - w, w)  # odd runs travel back
    poly, e = run_id // 4, (run_id // 2) % 2
    return p0[poly, e] + w[:, None] * d[poly, e], poly


def _features(scn: Scenario, b: int) -> tuple[Tensor, Tensor]:
    """Points [N, 2] (float64) and owning polyline [N] of scene b after polygon conversion, stop-sign
    removal and dropping every feature's last vertex (features with <= 2 points left are gone)."""
    mp = scn.map
    pts, owner = mp.points[b, :, :2].double(), mp.point_polyline[b]
    keep_p = mp.valid[b] & (mp.length[b] > 1) & (mp.kind[b] != MapKind.STOP_SIGN)
    is_poly = _isin(mp.kind[b], _POLYGON_KINDS)
    ok = mp.point_valid[b] & (owner >= 0)
    ok &= keep_p[owner.clamp(min=0)] & ~is_poly[owner.clamp(min=0)]
    polys = torch.nonzero(keep_p & is_poly & (mp.length[b] >= 3)).flatten()
    line, row = polygons_to_polylines(pts, mp.start[b, polys], mp.length[b, polys])
    x, i = torch.cat([pts[ok], line]), torch.cat([owner[ok], polys[row]])
    order = torch.sort(i, stable=True).indices  # contiguous per feature, original order inside
    x, i = x[order], i[order]
    last = torch.ones_like(i, dtype=torch.bool)
    last[:-1] = i[1:] != i[:-1]
    x, i = x[~last], i[~last]
    if len(i) == 0:
        return x, i
    keep = torch.bincount(i, minlength=mp.kind.shape[1])[i] > 2
    return x[keep], i[keep]


def _pieces(x: Tensor, owner: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Drop repeated points, split at feature boundaries and 3 m gaps.

    -> (points [N', 2], piece id [N'] (contiguous 0..), owner polyline per piece [n_pieces])."""
    if len(x) == 0:
        return x, owner, owner
    step = torch.zeros(len(x), dtype=x.dtype, device=x.device)
    step[1:] = (x[1:] - x[:-1]).norm(dim=-1)
    new_feature = torch.ones_like(owner, dtype=torch.bool)
    new_feature[1:] = owner[1:] != owner[:-1]
    keep = new_feature | (step > 1e-6)
    x, owner, step, new_feature = x[keep], owner[keep], step[keep], new_feature[keep]
    step[1:] = (x[1:] - x[:-1]).norm(dim=-1)
    start = new_feature | (step > GAP_SPLIT)
    piece = torch.cumsum(start.long(), 0) - 1
    return x, piece, owner[start]


def _resample(x: Tensor, piece: Tensor, num_pieces: int) -> tuple[Tensor, Tensor]:
    """Resample every piece at 0.5 m of arc length plus its exact end point.

    x [N, 2] float64, piece [N] -> (points [R, 2], piece id [R]); pieces of one point give one point."""
    dev = x.device
    seg = torch.zeros(len(x), dtype=x.dtype, device=dev)  # length of the interval ending at point i
    same = piece[1:] == piece[:-1]
    seg[1:] = torch.where(same, (x[1:] - x[:-1]).norm(dim=-1), torch.zeros_like(seg[1:]))
    length = torch.zeros(num_pieces, dtype=x.dtype, device=dev).index_add_(0, piece, seg)
    offset = torch.cumsum(length + 1.0, 0) - (length + 1.0)  # pieces 1 m apart on one global axis
    arc = torch.cumsum(seg, 0)
    first = torch.searchsorted(piece, torch.arange(num_pieces, device=dev))
    arc_global = arc - arc[first][piece] + offset[piece]
    n_reg = torch.floor(length / RESAMPLE_STEP + 1e-6).long() + 1
    has_end = (length - (n_reg - 1) * RESAMPLE_STEP) > 1e-3
    n = n_reg + has_end.long()
    rid = torch.repeat_interleave(torch.arange(num_pieces, device=dev), n)
    k = torch.arange(len(rid), device=dev) - (torch.cumsum(n, 0) - n)[rid]
    q = torch.minimum(k.to(x.dtype) * RESAMPLE_STEP, length[rid]) + offset[rid]
    last = first + torch.bincount(piece, minlength=num_pieces) - 1
    i = torch.searchsorted(arc_global, q, right=True) - 1
    i = torch.minimum(torch.maximum(i, first[rid]), (last[rid] - 1).clamp(min=first[rid]))
    j = torch.minimum(i + 1, last[rid])
    span = (arc_global[j] - arc_global[i]).clamp(min=1e-12)
    w = ((q - arc_global[i]) / span).clamp(0, 1).unsqueeze(-1)
    return x[i] + w * (x[j] - x[i]), rid


def _segments(pts: Tensor, rid: Tensor, num_pieces: int) -> tuple[Tensor, Tensor]:
    """Cut resampled pieces into 11-point segments (stride 10) plus a tail of >= 3 points.

    -> (point index [S, 11] into pts, the last one repeated for short tails; piece of each [S])."""
    dev = pts.device
    n = torch.bincount(rid, minlength=num_pieces)
    begin = torch.cumsum(n, 0) - n
    full = (n - 1).clamp(min=0) // SEGMENT_STRIDE
    tail = n - full * SEGMENT_STRIDE
    num = full + (tail >= 3).long()
    sid = torch.repeat_interleave(torch.arange(num_pieces, device=dev), num)
    j = torch.arange(len(sid), device=dev) - (torch.cumsum(num, 0) - num)[sid]
    idx = begin[sid, None] + j[:, None] * SEGMENT_STRIDE + torch.arange(SEGMENT_POINTS, device=dev)
    return torch.minimum(idx, (begin + n - 1)[sid, None]), sid


def segment_scene(scn: Scenario, b: int = 0) -> dict[str, Tensor]:
    """Segments of scene b, unpadded: xy [S, 2], heading [S], shape [S, 11, 2], point_type,
    polygon_class, light, polyline [S]."""
    point_type, polygon_class, light = feature_classes(scn, b)
    x, owner = _features(scn, b)
    x, piece, piece_owner = _pieces(x, owner)
    num_pieces = len(piece_owner)
    if num_pieces == 0:
        pts, idx, sid = x.new_zeros(0, 2), owner.new_zeros(0, SEGMENT_POINTS), owner.new_zeros(0)
    else:
        pts, rid = _resample(x, piece, num_pieces)
        idx, sid = _segments(pts, rid, num_pieces)
    seg = pts[idx]  # [S, 11, 2] float64
    d = seg[:, 1] - seg[:, 0]
    heading = torch.atan2(d[:, 1], d[:, 0])
    shape = to_local(seg, seg[:, :1], heading[:, None])
    poly = piece_owner[sid]
    return {"xy": seg[:, 0].float(), "heading": heading.float(), "shape": shape.float(),
            "point_type": point_type[poly], "polygon_class": polygon_class[poly], "light": light[poly],
            "polyline": poly}


def segment_map(scn: Scenario) -> MapTokens:
    """Map segments of every scene of ``scn``, padded to the largest S (see the module docstring)."""
    parts = [segment_scene(scn, b) for b in range(scn.num_scenes)]
    s = max([len(p["xy"]) for p in parts] + [1])
    dev = scn.device

    def pad(key: str, fill: float | int = 0) -> Tensor:
        rows = []
        for p in parts:
            t = p[key]
            extra = torch.full((s - len(t), *t.shape[1:]), fill, dtype=t.dtype, device=dev)
            rows.append(torch.cat([t, extra]))
        return torch.stack(rows)

    valid = torch.stack([torch.arange(s, device=dev) < len(p["xy"]) for p in parts])
    return MapTokens(xy=pad("xy"), heading=pad("heading"), shape=pad("shape"), point_type=pad("point_type"),
                     polygon_class=pad("polygon_class"), light=pad("light"), valid=valid,
                     polyline=pad("polyline", -1))
