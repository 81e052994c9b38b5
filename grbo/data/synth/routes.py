"""Routes (paths agents follow) and their static conflicts, as padded numpy arrays.

A vehicle route is in-lane far -> near -> connector -> out-lane near -> far; a crossing route is a
pedestrian path across one crosswalk; a sidewalk route runs along an arm beside the kerb. Every
route is resampled at ``STEP`` metres so that the simulator finds a point by ``s / STEP``.
A route's *element* is the stretch where it meets others (the connector, or the crosswalk), from
``elem_s0`` (stop line / kerb) to ``elem_s1``. ``conf0[r, q]`` is where route r's centreline first
comes within the conflict distance of route q's element (NaN: no conflict), ``conf1`` where it
last is; both in metres of arc length along r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grbo.data.synth.polyline import arc_length, offset, resample
from grbo.data.synth.roads import LEFT, RIGHT, STRAIGHT, Network, _edge_offsets

STEP = 0.5
VEHICLE, CROSSING, SIDEWALK = 0, 1, 2
MOVE_NONE = -1


@dataclass
class Routes:
    """R routes, N points each (padded by repeating the last point)."""

    pts: np.ndarray  # [R, N, 2] metres, local frame
    heading: np.ndarray  # [R, N] radians
    vlim: np.ndarray  # [R, N] m/s, curvature speed limit (lateral 2.5 m/s^2, braking-feasible)
    length: np.ndarray  # [R] metres
    kind: np.ndarray  # [R] VEHICLE / CROSSING / SIDEWALK
    movement: np.ndarray  # [R] STRAIGHT / LEFT / RIGHT, -1 for pedestrians
    arm_in: np.ndarray  # [R] arm the route enters from (crossing: the arm it crosses; -1 sidewalk)
    connector: np.ndarray  # [R] index into net.connectors (-1 for pedestrians)
    entry_lane: np.ndarray  # [R] feature id of the first lane (-1 for pedestrians)
    rightmost: np.ndarray  # [R] bool, starts in the arm's outer lane and ends in an outer lane
    elem_s0: np.ndarray  # [R] metres, stop line / kerb (inf: none)
    elem_s1: np.ndarray  # [R] metres, end of the connector / crosswalk
    lane_table: np.ndarray  # [R, F + 1] metres, where feature f starts along route r (NaN: not on it)
    lane_off: np.ndarray  # [R, 6] start of the route's k-th lane (inf padding)
    lane_ids: np.ndarray  # [R, 6] feature id of the route's k-th lane (F = dummy column)
    conf0: np.ndarray  # [R, R] metres along r, NaN where no conflict
    conf1: np.ndarray  # [R, R]


def build_routes(net: Network) -> Routes:
    rows: list[dict] = []
    for ci, c in enumerate(net.connectors):
        a, b = net.arms[c.arm_in], net.arms[c.arm_out]
        lanes = [*a.in_lanes[c.in_lane], c.feature, *b.out_lanes[c.out_lane]]
        polys = [net.features[f].pts for f in lanes]
        lens = [arc_length(p)[-1] for p in polys]
        offs = np.concatenate([[0.0], np.cumsum(lens)[:-1]])
        pts = np.concatenate([polys[0]] + [p[1:] for p in polys[1:]])
        rows.append(
            dict(
                pts=pts,
                kind=VEHICLE,
                movement=c.movement,
                arm_in=c.arm_in,
                connector=ci,
                entry=lanes[0],
                lanes=lanes,
                offs=offs,
                s0=offs[2],
                s1=offs[3],
                rightmost=c.in_lane == a.n_in - 1 and c.out_lane == b.n_out - 1,
            )
        )
    for arm, p, q in net.crosswalks:
        for u, w in ((p, q), (q, p)):
            pts = np.stack([u, w])
            total = float(np.linalg.norm(w - u))
            rows.append(
                dict(
                    pts=pts,
                    kind=CROSSING,
                    movement=MOVE_NONE,
                    arm_in=arm,
                    connector=-1,
                    entry=-1,
                    lanes=[],
                    offs=[],
                    s0=1.5,
                    s1=total - 1.5,
                    rightmost=False,
                )
            )
    for a in net.arms:
        n = min(len(a.ref), 70)
        for off in _edge_offsets(a):
            side = offset(a.ref[:n], off + np.sign(off) * 1.8)
            for pts in (side, side[::-1]):
                rows.append(
                    dict(
                        pts=pts,
                        kind=SIDEWALK,
                        movement=MOVE_NONE,
                        arm_in=-1,
                        connector=-1,
                        entry=-1,
                        lanes=[],
                        offs=[],
                        s0=np.inf,
                        s1=np.inf,
                        rightmost=False,
                    )
                )
    return _pack(rows, len(net.features))


def _pack(rows: list[dict], num_features: int) -> Routes:
    res = [resample(r["pts"], STEP) for r in rows]
    n = max(len(p) for p in res)
    r_count = len(rows)
    pts = np.stack([np.concatenate([p, np.repeat(p[-1:], n - len(p), 0)]) for p in res])
    d = np.diff(pts, axis=1)
    d = np.concatenate([d, d[:, -1:]], 1)
    for i, p in enumerate(res):  # padded tail keeps the last real direction
        d[i, len(p) - 1 :] = d[i, len(p) - 2]
    heading = np.arctan2(d[..., 1], d[..., 0])
    length = np.array([(len(p) - 1) * STEP for p in res])
    lane_table = np.full((r_count, num_features + 1), np.nan)
    lane_off = np.full((r_count, 6), np.inf)
    lane_ids = np.full((r_count, 6), num_features)
    for i, r in enumerate(rows):
        for k, (f, o) in enumerate(zip(r["lanes"], r["offs"])):
            lane_table[i, f], lane_off[i, k], lane_ids[i, k] = o, o, f
        if not r["lanes"]:
            lane_off[i, 0] = 0.0
    get = lambda key: np.array([r[key] for r in rows])  # noqa: E731
    routes = Routes(
        pts,
        heading,
        _speed_limit(heading, length),
        length,
        get("kind"),
        get("movement"),
        get("arm_in"),
        get("connector"),
        get("entry"),
        get("rightmost").astype(bool),
        get("s0").astype(float),
        get("s1").astype(float),
        lane_table,
        lane_off,
        lane_ids,
        np.full((r_count, r_count), np.nan),
        np.full((r_count, r_count), np.nan),
    )
    _conflicts(routes)
    return routes


def _speed_limit(heading: np.ndarray, length: np.ndarray, a_lat: float = 2.5, b: float = 1.5) -> np.ndarray:
    """Curvature-limited speed, made braking-feasible: v(s)^2 = min_{s' >= s} v_c(s')^2 + 2 b (s' - s)."""
    dpsi = np.abs(np.angle(np.exp(1j * np.diff(heading, axis=1))))
    kappa = np.concatenate([dpsi, dpsi[:, -1:]], 1) / STEP
    # Smooth curvature over ~3 m so that single kinks do not dominate.
    kern = np.ones(7) / 7
    kappa = np.stack([np.convolve(k, kern, mode="same") for k in kappa])
    vc2 = a_lat / np.maximum(kappa, 1e-4)
    s = np.arange(heading.shape[1]) * STEP
    q = vc2 + 2 * b * s
    qmin = np.minimum.accumulate(q[:, ::-1], axis=1)[:, ::-1]
    return np.sqrt(np.clip(qmin - 2 * b * s, 0.0, 40.0**2))


def _conflicts(r: Routes) -> None:
    """Fill conf0 / conf1 from the distances between route elements (vehicle-vehicle 2.6 m,
    vehicle-pedestrian 3.2 m); routes sharing an entry lane (diverging) do not conflict."""
    idx = [
        np.flatnonzero(
            np.isfinite(r.elem_s0[i])
            & (np.arange(r.pts.shape[1]) * STEP >= r.elem_s0[i])
            & (np.arange(r.pts.shape[1]) * STEP <= r.elem_s1[i])
        )
        for i in range(len(r.length))
    ]
    idx = [i_[::2] for i_ in idx]  # 1 m spacing is enough to locate conflicts
    has = [i for i in range(len(idx)) if len(idx[i])]
    pts = np.concatenate([r.pts[i, idx[i]] for i in has])
    owner = np.concatenate([np.full(len(idx[i]), i) for i in has])
    pts = pts.astype(np.float32)
    dist2 = (pts[:, None, 0] - pts[None, :, 0]) ** 2 + (pts[:, None, 1] - pts[None, :, 1]) ** 2
    veh = r.kind[owner] == VEHICLE
    thr = np.where(veh[:, None] & veh[None], 2.6, 3.2)
    close = dist2 < thr * thr
    starts = np.concatenate([[0], np.cumsum([len(idx[i]) for i in has])[:-1]])
    s_pt = np.concatenate([idx[i] for i in has]) * STEP
    hit = np.logical_or.reduceat(close, starts, axis=1)  # [points, elements]
    first = np.minimum.reduceat(np.where(hit, s_pt[:, None], np.inf), starts, axis=0)  # [elements, elements]
    last = np.maximum.reduceat(np.where(hit, s_pt[:, None], -np.inf), starts, axis=0)
    h = np.array(has)
    kind, entry = r.kind[h], r.entry_lane[h]
    skip = (kind[:, None] != VEHICLE) & (kind[None] != VEHICLE)
    skip |= (kind[:, None] == VEHICLE) & (entry[:, None] == entry[None])
    np.fill_diagonal(skip, True)
    ok = np.isfinite(first) & ~skip
    r.conf0[np.ix_(h, h)] = np.where(ok, first, np.nan)
    r.conf1[np.ix_(h, h)] = np.where(ok, last, np.nan)


__all__ = ["Routes", "build_routes", "VEHICLE", "CROSSING", "SIDEWALK", "STRAIGHT", "LEFT", "RIGHT"]
