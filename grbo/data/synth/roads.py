"""Procedural road network around one junction (4-way or T), in a local frame centred on it.

The network is built from *arms*: roads leaving the junction at an angle, straight near the
junction and optionally curving further out, with 1 or 2 lanes per direction (right-hand traffic).
Each arm lane is split into a near and a far segment (WOMD lanes are short polylines chained by
successor links). Junction *connector* lanes join every incoming lane end to the outgoing lanes it
may turn into (straight from every lane, left from the innermost, right from the outermost).
Crosswalks sit in the junction mouth, 1 m past each arm's stop line. The junction is signalized
(two phase groups), all-way stop, two-way stop (minor arms stop) or yield (minor arms yield).

Everything is numpy, metres and radians, local frame (junction centre at the origin); ``record``
moves it to WOMD-like scene coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grbo.constants import LaneType, LinkKind, MapKind, RoadEdgeType, RoadLineType
from grbo.data.synth.polyline import arc_length, arm_reference, bezier, closed_box, offset, resample, tangents

LANE_WIDTH = 3.6
MAP_STEP = 0.5  # metres between map points (as in WOMD)
CONTROLS = ("signal", "all_way_stop", "two_way_stop", "yield")
STRAIGHT, LEFT, RIGHT = 0, 1, 2


@dataclass
class Feature:
    """One map polyline: MapKind, WOMD sub-type, points [N, 2] (local frame), speed limit m/s."""

    kind: int
    type: int
    pts: np.ndarray
    speed_limit: float = 0.0


@dataclass
class Arm:
    angle: float  # outward heading at the junction, radians
    n_in: int  # lanes driving towards the junction
    n_out: int  # lanes driving away
    ref: np.ndarray  # [K, 2] reference line (road centre) from the arm start outward
    major: bool  # has priority at stop / yield junctions
    parking: bool  # a parking strip beside the outer lanes
    in_lanes: list[list[int]] = field(default_factory=list)  # per lane k: [far, near] feature ids
    out_lanes: list[list[int]] = field(default_factory=list)  # per lane k: [near, far]


@dataclass
class Connector:
    feature: int
    arm_in: int
    arm_out: int
    movement: int  # STRAIGHT / LEFT / RIGHT
    in_lane: int  # lane index k on the incoming arm
    out_lane: int


@dataclass
class Network:
    """A junction map plus what traffic needs to drive on it."""

    control: str
    features: list[Feature]
    links: list[tuple[int, int, int]]
    arms: list[Arm]
    connectors: list[Connector]
    crosswalks: list[tuple[int, np.ndarray, np.ndarray]]  # (arm, crossing start, end) local frame
    core_radius: float  # junction box radius (crosswalks lie just outside)
    arm_start: float  # distance of stop lines from the centre
    speed_limit: float
    phase_group: np.ndarray  # [num_arms] int, signal phase group of each arm (0 / 1)


def build_network(
    rng: np.random.Generator, *, four_way_prob: float = 0.65, control: str | None = None
) -> Network:
    """Sample a junction network. ``control`` forces one of CONTROLS (default: random)."""
    four = rng.random() < four_way_prob
    base = np.array([0.0, 0.5, 1.0, 1.5]) * np.pi
    if not four:
        base = np.delete(base, rng.integers(4))
    angles = base + rng.uniform(-0.12, 0.12, len(base)) + rng.uniform(0, 2 * np.pi)
    if control is None:
        control = str(rng.choice(CONTROLS, p=[0.5, 0.2, 0.2, 0.1]))
    if control not in CONTROLS:
        raise ValueError(f"control={control!r}: expected one of {CONTROLS}")
    major_pair = _major_pair(angles, rng)
    major_lanes = int(rng.choice([1, 2], p=[0.45, 0.55]))
    speed_limit = float(rng.choice([11.2, 13.4, 15.6]))  # 25 / 30 / 35 mph
    arms = []
    for i, ang in enumerate(angles):
        major = i in major_pair
        n = major_lanes if major else int(rng.choice([1, 2], p=[0.75, 0.25]))
        arms.append(Arm(float(ang), n, n, np.zeros((0, 2)), major, bool(rng.random() < 0.45)))
    half = max(max(a.n_in, a.n_out) for a in arms) * LANE_WIDTH
    core = half + rng.uniform(2.5, 5.0)
    arm_start = core + 5.5
    for a in arms:
        u = np.array([np.cos(a.angle), np.sin(a.angle)])
        length = rng.uniform(80.0, 115.0)
        kappa = 0.0 if rng.random() < 0.55 else rng.choice([-1, 1]) / rng.uniform(60.0, 140.0)
        a.ref = arm_reference(u * arm_start, a.angle, length, rng.uniform(25.0, 45.0), kappa)
    group = np.array([0 if i in major_pair else 1 for i in range(len(arms))])
    net = Network(control, [], [], arms, [], [], core, arm_start, speed_limit, group)
    _add_arm_lanes(net, rng)
    _add_connectors(net)
    _add_lines_and_edges(net)
    _add_crosswalks(net, rng)
    if control in ("all_way_stop", "two_way_stop"):
        _add_stop_signs(net)
    return net


def _major_pair(angles: np.ndarray, rng: np.random.Generator) -> tuple[int, ...]:
    """The two most opposite arms form the major (through) road."""
    n = len(angles)
    best, pair = -1.0, (0, 1)
    start = int(rng.integers(n))
    for ii in range(n):
        i = (ii + start) % n
        for j in range(i + 1, n):
            d = abs(np.cos((angles[i] - angles[j]) / 2.0))
            if 1.0 - d > best + 1e-6:
                best, pair = 1.0 - d, (i, j)
    return pair


def _add(net: Network, kind: int, typ: int, pts: np.ndarray, speed: float = 0.0) -> int:
    net.features.append(Feature(int(kind), int(typ), np.asarray(pts, dtype=np.float64), speed))
    return len(net.features) - 1


def _add_arm_lanes(net: Network, rng: np.random.Generator) -> None:
    """Arm lanes (split near/far at a random distance), neighbour and successor links."""
    for a in net.arms:
        split = int(rng.integers(15, max(16, len(a.ref) - 20)))
        for k in range(a.n_out):
            line = resample(offset(a.ref, -(k + 0.5) * LANE_WIDTH), MAP_STEP)
            cut = int(split / MAP_STEP)
            near = _add(net, MapKind.LANE, LaneType.SURFACE_STREET, line[: cut + 1], net.speed_limit)
            far = _add(net, MapKind.LANE, LaneType.SURFACE_STREET, line[cut:], net.speed_limit)
            net.links.append((near, far, LinkKind.SUCCESSOR))
            a.out_lanes.append([near, far])
        for k in range(a.n_in):
            line = resample(offset(a.ref, (k + 0.5) * LANE_WIDTH), MAP_STEP)[::-1]
            cut = len(line) - 1 - int(split / MAP_STEP)
            far = _add(net, MapKind.LANE, LaneType.SURFACE_STREET, line[: cut + 1], net.speed_limit)
            near = _add(net, MapKind.LANE, LaneType.SURFACE_STREET, line[cut:], net.speed_limit)
            net.links.append((far, near, LinkKind.SUCCESSOR))
            a.in_lanes.append([far, near])
        # Lane k = 0 is the innermost (next to the centre line): its right neighbour is k + 1.
        for lanes in (a.out_lanes, a.in_lanes):
            for k in range(len(lanes) - 1):
                for seg in range(2):
                    net.links.append((lanes[k][seg], lanes[k + 1][seg], LinkKind.RIGHT_NEIGHBOR))
                    net.links.append((lanes[k + 1][seg], lanes[k][seg], LinkKind.LEFT_NEIGHBOR))


def _turn(arm_in: Arm, arm_out: Arm) -> float:
    """Signed turn angle from driving into arm_in's end to leaving along arm_out (left > 0)."""
    return float(np.angle(np.exp(1j * (arm_out.angle - arm_in.angle - np.pi))))


def _add_connectors(net: Network) -> None:
    for i, a in enumerate(net.arms):
        for j, b in enumerate(net.arms):
            if i == j:
                continue
            turn = _turn(a, b)
            if abs(turn) < np.pi / 4:
                pairs, move = [(k, k) for k in range(min(a.n_in, b.n_out))], STRAIGHT
            elif turn > 0:
                pairs, move = [(0, 0)], LEFT
            else:
                pairs, move = [(a.n_in - 1, b.n_out - 1)], RIGHT
            for k, m in pairs:
                src = net.features[a.in_lanes[k][1]].pts
                dst = net.features[b.out_lanes[m][0]].pts
                h0 = float(np.arctan2(*(src[-1] - src[-2])[::-1]))
                h3 = float(np.arctan2(*(dst[1] - dst[0])[::-1]))
                pts = bezier(src[-1], h0, dst[0], h3, MAP_STEP)
                fid = _add(net, MapKind.LANE, LaneType.SURFACE_STREET, pts, net.speed_limit)
                net.links.append((a.in_lanes[k][1], fid, LinkKind.SUCCESSOR))
                net.links.append((fid, b.out_lanes[m][0], LinkKind.SUCCESSOR))
                net.connectors.append(Connector(fid, i, j, move, k, m))


def _edge_offsets(a: Arm) -> tuple[float, float]:
    """(left, right) kerb offsets from the reference line, metres (right is negative)."""
    park = 2.6 if a.parking else 0.6
    return a.n_in * LANE_WIDTH + park, -(a.n_out * LANE_WIDTH + park)


def _add_lines_and_edges(net: Network) -> None:
    order = np.argsort([a.angle % (2 * np.pi) for a in net.arms])
    for a in net.arms:
        _add(net, MapKind.ROAD_LINE, RoadLineType.SOLID_DOUBLE_YELLOW, resample(a.ref, MAP_STEP))
        for k in range(1, a.n_out):
            _add(
                net,
                MapKind.ROAD_LINE,
                RoadLineType.BROKEN_SINGLE_WHITE,
                resample(offset(a.ref, -k * LANE_WIDTH), MAP_STEP),
            )
        for k in range(1, a.n_in):
            _add(
                net,
                MapKind.ROAD_LINE,
                RoadLineType.BROKEN_SINGLE_WHITE,
                resample(offset(a.ref, k * LANE_WIDTH), MAP_STEP),
            )
        u = np.array([np.cos(a.angle), np.sin(a.angle)])
        throat = np.stack([u * net.core_radius, a.ref[0]])
        full = np.concatenate([resample(throat, 1.0)[:-1], a.ref])
        # WOSAC winds road edges with the road on their left: the right kerb runs outwards, the
        # left kerb back towards the junction (the kerb returns below then close the boundary
        # counter-clockwise around the road)
        left, right = _edge_offsets(a)
        _add(net, MapKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, resample(offset(full, left), MAP_STEP)[::-1].copy())
        _add(net, MapKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, resample(offset(full, right), MAP_STEP))
    # Kerb returns between angularly adjacent arms (a's left kerb to the next arm's right kerb).
    for ii in range(len(order)):
        a, b = net.arms[order[ii]], net.arms[order[(ii + 1) % len(order)]]
        ua, ub = np.array([np.cos(a.angle), np.sin(a.angle)]), np.array([np.cos(b.angle), np.sin(b.angle)])
        na, nb = np.array([-ua[1], ua[0]]), np.array([-ub[1], ub[0]])
        p0 = ua * net.core_radius + na * _edge_offsets(a)[0]
        p3 = ub * net.core_radius + nb * _edge_offsets(b)[1]
        curve = bezier(p0, a.angle + np.pi, p3, b.angle, MAP_STEP, tension=0.45)
        _add(net, MapKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, curve)


def _add_crosswalks(net: Network, rng: np.random.Generator) -> None:
    for i, a in enumerate(net.arms):
        if rng.random() < 0.15:
            continue  # not every junction mouth is marked
        u = np.array([np.cos(a.angle), np.sin(a.angle)])
        n = np.array([-u[1], u[0]])
        left, right = _edge_offsets(a)
        centre = u * (net.core_radius + 2.5) + n * (left + right) / 2
        half = (left - right) / 2
        _add(net, MapKind.CROSSWALK, 0, closed_box(centre, a.angle + np.pi / 2, half, 2.0))
        net.crosswalks.append((i, centre - n * (half + 1.5), centre + n * (half + 1.5)))


def _add_stop_signs(net: Network) -> None:
    for a in net.arms:
        if net.control == "two_way_stop" and a.major:
            continue
        u = np.array([np.cos(a.angle), np.sin(a.angle)])
        n = np.array([-u[1], u[0]])
        pos = u * (net.arm_start + 0.5) + n * (_edge_offsets(a)[0] - 0.3)
        sid = _add(net, MapKind.STOP_SIGN, 0, pos[None])
        for lanes in a.in_lanes:
            net.links.append((sid, lanes[1], LinkKind.STOP_SIGN_CONTROLS))


def signal_states(net: Network, times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Two-group fixed-time plan. times [T] seconds -> [num_connectors, T] int SignalState values.

    Group g is green for g_g seconds, then 3.5 s amber, then 1.5 s all red; the cycle starts at a
    random offset so that scenes begin anywhere in it. Left turns are permissive (GO with green).
    """
    from grbo.constants import SignalState

    green = rng.uniform(8.0, 18.0, 2)
    amber, red = 3.5, 1.5
    seg = np.array([green[0], amber, red, green[1], amber, red])
    edges = np.concatenate([[0.0], np.cumsum(seg)])
    phase = np.searchsorted(edges, (times + rng.uniform(0, edges[-1])) % edges[-1], side="right") - 1
    by_group = np.full((2, len(times)), int(SignalState.STOP))
    for g in range(2):
        by_group[g][phase == 3 * g] = SignalState.GO
        by_group[g][phase == 3 * g + 1] = SignalState.CAUTION
    arm_group = net.phase_group[[c.arm_in for c in net.connectors]]
    return by_group[arm_group]


def lane_heading(pts: np.ndarray) -> np.ndarray:
    """Heading per point of a polyline [N, 2] -> [N] radians."""
    t = tangents(pts)
    return np.arctan2(t[:, 1], t[:, 0])


__all__ = ["Network", "build_network", "signal_states", "arc_length", "lane_heading"]
