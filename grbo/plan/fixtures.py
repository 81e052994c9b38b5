"""Hand-made scenes for planner tests and benchmarks, built in code (no files).

``scenario_from_arrays`` turns plain arrays (agent poses on the 10 Hz grid, lane centerlines,
road edges, signal-controlled lanes) into a B = 1 ``Scenario``. ``four_way_scene`` builds an
unsignalized 4-way crossing whose SDC goes straight or turns right, with cross traffic.
Scene frame, metres, radians; T = 91 steps at 10 Hz with the current step at index 10.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from grbo.constants import DT, NUM_STEPS, AgentKind, MapKind, SignalState
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals


def scenario_from_arrays(
    xy: np.ndarray,
    heading: np.ndarray,
    valid: np.ndarray,
    *,
    lanes: Sequence[np.ndarray] = (),
    road_edges: Sequence[np.ndarray] = (),
    signal_lanes: Sequence[int] = (),
    kind: np.ndarray | None = None,
    size: np.ndarray | None = None,
    sdc: int = 0,
    scenario_id: str = "fixture",
) -> Scenario:
    """A B = 1 Scenario from arrays.

    xy [A, 91, 2], heading [A, 91], valid [A, 91] bool; lanes / road_edges: polylines [n_i, 2];
    signal_lanes: indices into ``lanes`` controlled by a signal (GO at every step);
    kind [A] AgentKind (default vehicles), size [A, 3] (default 4.8 x 2.0 x 1.6 m).
    Velocities are finite differences of xy (forward at step 0).
    """
    a, t = valid.shape
    if t != NUM_STEPS or xy.shape != (a, t, 2) or heading.shape != (a, t):
        raise ValueError(f"scenario_from_arrays: xy {xy.shape}, heading {heading.shape}, valid {valid.shape}")
    vel = np.zeros_like(xy)
    vel[:, 1:] = (xy[:, 1:] - xy[:, :-1]) / DT
    vel[:, 0] = vel[:, 1]
    xyz = np.concatenate([xy, np.zeros((a, t, 1))], -1)
    kind = np.zeros(a, np.int64) if kind is None else np.asarray(kind, np.int64)
    size = np.tile([[4.8, 2.0, 1.6]], (a, 1)) if size is None else np.asarray(size)
    w = np.asarray(valid, bool)
    agents = AgentTracks(
        xyz=_t(xyz * w[..., None], torch.float32), heading=_t(heading * w, torch.float32),
        velocity=_t(vel * w[..., None], torch.float32), valid=_t(w, torch.bool),
        size=_t(size, torch.float32), kind=_t(kind, torch.int64),
        object_id=torch.arange(a, dtype=torch.int64)[None],
        is_sdc=_t(np.arange(a) == sdc, torch.bool), to_predict=_t(np.arange(a) == sdc, torch.bool),
        of_interest=torch.zeros(1, a, dtype=torch.bool), mask=torch.ones(1, a, dtype=torch.bool))
    polylines = [(p, MapKind.LANE) for p in lanes] + [(p, MapKind.ROAD_EDGE) for p in road_edges]
    mp = _map(polylines)
    sig = _signals(signal_lanes)
    return Scenario((scenario_id,), agents, mp, sig).validate()


def _t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype)[None]


def _map(polylines: list[tuple[np.ndarray, MapKind]]) -> MapPolylines:
    pts, dirs, owner, kind, start, length = [], [], [], [], [], []
    for i, (p, k) in enumerate(polylines):
        p = np.asarray(p, np.float64)
        d = np.diff(p, axis=0)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        d = np.concatenate([d, d[-1:]], 0)
        start.append(sum(len(q) for q in pts))
        pts.append(p)
        dirs.append(d)
        owner.append(np.full(len(p), i))
        kind.append(int(k))
        length.append(len(p))
    n_p = len(polylines)
    if n_p:
        points = np.concatenate([np.concatenate(pts), np.zeros((sum(length), 1))], 1)
        point_dir, point_polyline = np.concatenate(dirs), np.concatenate(owner)
    else:
        points, point_dir, point_polyline = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0)
    m = len(points)
    return MapPolylines(
        points=_t(points, torch.float32), point_dir=_t(point_dir, torch.float32),
        point_polyline=_t(point_polyline, torch.int64), point_valid=torch.ones(1, m, dtype=torch.bool),
        kind=_t(np.array(kind, np.int64).reshape(n_p), torch.int64),
        type=torch.zeros(1, n_p, dtype=torch.int64),
        feature_id=torch.arange(n_p, dtype=torch.int64)[None],
        start=_t(np.array(start).reshape(n_p), torch.int64),
        length=_t(np.array(length).reshape(n_p), torch.int64), speed_limit=torch.zeros(1, n_p),
        valid=torch.ones(1, n_p, dtype=torch.bool), links=torch.zeros(1, 0, 3, dtype=torch.int64),
        link_valid=torch.zeros(1, 0, dtype=torch.bool))


def _signals(lanes: Sequence[int]) -> TrafficSignals:
    n = len(lanes)
    return TrafficSignals(
        lane=torch.as_tensor(list(lanes), dtype=torch.int64).reshape(1, n),
        lane_id=torch.as_tensor(list(lanes), dtype=torch.int64).reshape(1, n),
        state=torch.full((1, n, NUM_STEPS), int(SignalState.GO), dtype=torch.int64),
        valid=torch.ones(1, n, NUM_STEPS, dtype=torch.bool), stop_point=torch.zeros(1, n, 3),
        mask=torch.ones(1, n, dtype=torch.bool))


def arc_path(start: tuple[float, float], heading0: float, speed: float, turn: float,
             straight_before: float = 15.0, radius: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """Constant-speed path on the 10 Hz grid: ``straight_before`` metres (after index 10) straight,
    then an arc of ``radius`` turning by ``turn`` radians (negative = right), then straight.
    Returns xy [91, 2] and heading [91]; arc length is measured from index 10 (negative before)."""
    s = (np.arange(NUM_STEPS) - 10) * DT * speed
    arc = abs(turn) * radius
    side = math.copysign(1.0, turn) if turn else 0.0
    xy_local = np.zeros((NUM_STEPS, 2))
    head_local = np.zeros(NUM_STEPS)
    for i, si in enumerate(s):
        if si <= straight_before or turn == 0:
            xy_local[i] = (si, 0.0)
        elif si <= straight_before + arc:
            phi = (si - straight_before) / radius
            xy_local[i] = (straight_before + radius * math.sin(phi), side * radius * (1 - math.cos(phi)))
            head_local[i] = side * phi
        else:
            ex, ey = straight_before + radius * math.sin(abs(turn)), side * radius * (1 - math.cos(abs(turn)))
            rest = si - straight_before - arc
            xy_local[i] = (ex + rest * math.cos(turn), ey + rest * math.sin(turn))
            head_local[i] = turn
    c, sn = math.cos(heading0), math.sin(heading0)
    rot = np.array([[c, -sn], [sn, c]])
    return xy_local @ rot.T + np.asarray(start), head_local + heading0


def four_way_scene(turn: str = "straight", *, signalized: bool = False, cross_traffic: bool = True,
                   speed: float = 6.0, scenario_id: str | None = None) -> Scenario:
    """A 4-way crossing at the origin (roads along x and y, one lane each way, 3.5 m lanes).
    The SDC approaches from -x heading +x in the lane y = -1.75 and goes ``"straight"`` or turns
    ``"right"`` (onto -y). With ``cross_traffic`` one vehicle crosses along +y well after the SDC
    would have passed, one follows the SDC. ``signalized`` puts a signal on the SDC's lane."""
    turn_rad = {"straight": 0.0, "right": -math.pi / 2, "left": math.pi / 2}[turn]
    # turns follow the corner lanes: radius 3.5 m starting 5.25 m before the crossing centre
    ego_xy, ego_h = arc_path((-25.0, -1.75), 0.0, speed, turn_rad, straight_before=19.75, radius=3.5)
    tracks = [(ego_xy, ego_h)]
    if cross_traffic:
        tracks.append(arc_path((1.75, -60.0), math.pi / 2, speed, 0.0))
        tracks.append(arc_path((-40.0, -1.75), 0.0, speed, turn_rad, straight_before=34.75, radius=3.5))
    xy = np.stack([p for p, _ in tracks])
    heading = np.stack([h for _, h in tracks])
    valid = np.ones(xy.shape[:2], bool)
    line = np.linspace(-80, 80, 161)
    lanes = [np.stack([line, np.full_like(line, -1.75)], 1), np.stack([-line, np.full_like(line, 1.75)], 1),
             np.stack([np.full_like(line, 1.75), line], 1), np.stack([np.full_like(line, -1.75), -line], 1)]
    phi = np.linspace(0, math.pi / 2, 12)
    right = np.stack([-5.25 + 3.5 * np.sin(phi), -5.25 + 3.5 * np.cos(phi)], 1)  # +x -> -y corner lane
    lanes.append(right)
    edges = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            # one L-shaped kerb per quadrant, wound so that the road lies on its left
            arm = np.linspace(80, 3.5, 40)
            kerb = np.concatenate([np.stack([sx * arm, np.full_like(arm, sy * 3.5)], 1),
                                   np.stack([np.full_like(arm, sx * 3.5), sy * arm[::-1]], 1)[1:]])
            edges.append(kerb[::-1].copy() if sx * sy < 0 else kerb)
    return scenario_from_arrays(
        xy, heading, valid, lanes=lanes, road_edges=edges, signal_lanes=[0] if signalized else [],
        kind=np.full(len(tracks), int(AgentKind.VEHICLE)), scenario_id=scenario_id or f"four_way_{turn}")


def grid_vocab(speeds: Sequence[float] = tuple(np.linspace(0.0, 16.0, 17)),
               accels: Sequence[float] = (-4.0, -2.0, 0.0, 2.0, 4.0),
               yaw_rates: Sequence[float] = (-0.6, -0.3, -0.1, 0.0, 0.1, 0.3, 0.6)):
    """A small hand-made ``MotionVocab``: constant-acceleration, constant-yaw-rate 0.5 s segments
    for every (start speed m/s, acceleration m/s^2, yaw rate rad/s) on a grid (negative distances
    clamped to a stop), the same for the three agent types. K = len(speeds) * len(accels) * len(yaw_rates)."""
    from grbo.tokens.vocab import MotionVocab  # tokens sit above data; imported where needed

    t = np.arange(6) * DT
    rows = []
    for v in speeds:
        for acc in accels:
            for w in yaw_rates:
                s = np.maximum.accumulate(np.maximum(v * t + 0.5 * acc * t**2, 0.0))
                h = w * t
                ds = np.diff(s, prepend=0.0)
                mid = h - 0.5 * w * DT
                x, y = np.cumsum(ds * np.cos(mid)), np.cumsum(ds * np.sin(mid))
                rows.append(np.stack([x, y, h], -1))
    traj = np.stack(rows)[None].repeat(3, 0).astype(np.float32)  # [3, K, 6, 3]
    return MotionVocab.from_traj(torch.from_numpy(traj), meta={"source": "grbo.plan.fixtures.grid_vocab"})
