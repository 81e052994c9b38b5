"""Who appears in a scene: arrival processes per entry lane and crosswalk, parked vehicles, box
sizes, and the per-route rules (signal gate, stop rule, priority) the simulator needs."""

from __future__ import annotations

import numpy as np

from grbo.constants import AgentKind, SignalState
from grbo.data.synth.roads import LANE_WIDTH, LEFT, Network, signal_states
from grbo.data.synth.routes import CROSSING, SIDEWALK, VEHICLE, Routes
from grbo.data.synth.traffic import DT, Pool

MOVE_WEIGHT = np.array([0.45, 0.3, 0.25])  # straight, left, right


def _arrivals(rate: float, horizon: float, rng: np.random.Generator, min_gap: float) -> np.ndarray:
    """Poisson arrival times (s) in [0, horizon) with a minimum headway."""
    n = rng.poisson(rate * horizon * 1.5) + 1
    gaps = np.maximum(rng.exponential(1.0 / max(rate, 1e-6), n), min_gap)
    t = np.cumsum(gaps) - gaps[0] * rng.random()
    return t[t < horizon]


def sample_sizes(kind: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Box length, width, height (m) by type. kind [N] -> [N, 3]."""
    n = len(kind)
    car = np.stack(
        [
            np.clip(rng.normal(4.7, 0.35, n), 3.8, 5.6),
            np.clip(rng.normal(1.95, 0.1, n), 1.7, 2.2),
            rng.uniform(1.45, 1.9, n),
        ],
        1,
    )
    big = rng.random(n) < 0.05
    car[big] = np.stack([rng.uniform(7.0, 11.0, n), rng.uniform(2.4, 2.6, n), rng.uniform(2.8, 3.4, n)], 1)[
        big
    ]
    ped = np.stack([rng.uniform(0.45, 0.8, n), rng.uniform(0.45, 0.8, n), rng.uniform(1.5, 1.9, n)], 1)
    cyc = np.stack([rng.uniform(1.6, 1.95, n), rng.uniform(0.6, 0.85, n), rng.uniform(1.5, 1.8, n)], 1)
    out = np.where((kind == AgentKind.PEDESTRIAN)[:, None], ped, car)
    return np.where((kind == AgentKind.CYCLIST)[:, None], cyc, out)


def sample_pool(
    net: Network,
    routes: Routes,
    total_steps: int,
    rng: np.random.Generator,
    density: float = 1.0,
    cyclist_prob: float = 0.07,
) -> Pool:
    """Vehicles/cyclists per entry lane, pedestrians per crosswalk and sidewalk, parked cars."""
    horizon = total_steps * DT
    rho = density * rng.uniform(0.85, 1.4)
    rows: list[tuple[int, int, int, float, float]] = []  # (kind, route, step, s_init, v_init)
    for a in net.arms:
        for lanes in a.in_lanes:
            cand = np.flatnonzero(routes.entry_lane == lanes[0])
            w = MOVE_WEIGHT[routes.movement[cand]]
            rate = rho * rng.uniform(0.05, 0.12) * (1.4 if a.major else 1.0)
            rate *= 0.6 if net.control == "all_way_stop" else 1.0
            times = _arrivals(rate, horizon, rng, 1.8)
            s_stop = routes.elem_s0[cand[0]]
            init = np.cumsum(8.0 + rng.exponential(18.0 / rho, 12))
            init = init[init < s_stop - 10.0]
            starts = [(int(t / DT), 0.0) for t in times] + [(0, float(s_stop - x)) for x in init]
            for step, s in starts:
                r = int(rng.choice(cand, p=w / w.sum()))
                cyc = routes.rightmost[r] and routes.movement[r] != LEFT and rng.random() < cyclist_prob
                kind = AgentKind.CYCLIST if cyc else AgentKind.VEHICLE
                rows.append((int(kind), r, step, s, 0.0 if s <= 0 else net.speed_limit * 0.6))
    for r in np.flatnonzero(routes.kind != VEHICLE):
        rate = rho * (rng.uniform(0.006, 0.03) if routes.kind[r] == CROSSING else rng.uniform(0.003, 0.012))
        for t in _arrivals(rate, horizon, rng, 2.0):
            rows.append((int(AgentKind.PEDESTRIAN), int(r), int(t / DT), 0.0, 0.0))
        if routes.kind[r] == SIDEWALK and rng.random() < 0.15 * rho:
            rows.append(
                (int(AgentKind.PEDESTRIAN), int(r), 0, float(rng.uniform(1, routes.length[r] - 1)), 1.2)
            )
    parked = _parked(net, rng)
    kind = np.array([r[0] for r in rows] + [int(AgentKind.VEHICLE)] * len(parked), dtype=np.int64)
    route = np.array([r[1] for r in rows] + [-1] * len(parked), dtype=np.int64)
    step = np.array([r[2] for r in rows] + [0] * len(parked), dtype=np.int64)
    s_init = np.array([r[3] for r in rows] + [1.0] * len(parked))
    v_init = np.array([r[4] for r in rows] + [0.0] * len(parked))
    ped = kind == AgentKind.PEDESTRIAN
    d_mean = np.where(
        ped, np.clip(rng.normal(-0.95, 0.2, len(kind)), -1.4, -0.6), rng.normal(0, 0.12, len(kind))
    )
    d_mean = np.where(kind == AgentKind.CYCLIST, -1.0 + rng.normal(0, 0.1, len(kind)), d_mean)
    pose = np.zeros((len(kind), 3))
    if parked:
        pose[-len(parked) :] = np.array(parked)
    size = sample_sizes(kind, rng)
    if parked:  # no trucks in parking strips
        size[-len(parked) :] = np.minimum(size[-len(parked) :], [5.4, 2.1, 2.0])
    order = np.argsort(step, kind="stable")  # spawn queues are first-come-first-served
    return Pool(
        kind[order],
        size[order],
        route[order],
        step[order],
        s_init[order],
        v_init[order],
        d_mean[order],
        pose[order],
    )


def _parked(net: Network, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """Parked cars along arms with a parking strip: (x, y, heading) local frame."""
    out = []
    for a in net.arms:
        if not a.parking:
            continue
        tang = np.gradient(a.ref, axis=0)
        for side, off in ((-1, -(a.n_out * LANE_WIDTH + 1.3)), (1, a.n_in * LANE_WIDTH + 1.3)):
            pos = 14.0 + np.cumsum(rng.uniform(6.5, 22.0, 8))
            for p in pos[pos < len(a.ref) - 6][: rng.integers(0, 6)]:
                i = int(p)
                t = tang[i] / np.linalg.norm(tang[i])
                xy = a.ref[i] + off * np.array([-t[1], t[0]])
                h = np.arctan2(t[1], t[0]) + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.03)
                out.append((float(xy[0]), float(xy[1]), float(h)))
    return out


def junction_rules(
    net: Network, routes: Routes, total_steps: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> (gate_state [R, S] SignalState, stop_rule [R] bool, prio [R, R] bool, conn_state [C, S]).

    ``prio[r, q]``: route q must yield to route r. Pedestrians on crosswalks have priority over
    vehicles; at signals straight/right beat permissive lefts; at stop/yield junctions the major
    road beats the minor one, then straight/right beat left. Ties are resolved by arrival order.
    """
    r_count = len(routes.length)
    times = np.arange(total_steps) * DT
    gate = np.full((r_count, total_steps), int(SignalState.GO), dtype=np.int64)
    conn_state = np.full((len(net.connectors), total_steps), int(SignalState.GO), dtype=np.int64)
    veh = routes.kind == VEHICLE
    if net.control == "signal":
        conn_state = signal_states(net, times, rng)
        gate[veh] = conn_state[routes.connector[veh]]
        for r in np.flatnonzero(routes.kind == CROSSING):
            red = (
                conn_state[[c.arm_in == routes.arm_in[r] for c in net.connectors]] == SignalState.STOP
            ).all(0)
            gate[r] = np.where(
                _remaining(red) * DT > routes.length[r] / 1.1, SignalState.GO, SignalState.STOP
            )
    major = np.array([net.arms[a].major if a >= 0 else False for a in routes.arm_in])
    stop_rule = veh & {"all_way_stop": True, "two_way_stop": ~major}.get(net.control, np.zeros(r_count, bool))
    rank = np.where(routes.movement == LEFT, 1, 2)
    prio = rank[:, None] > rank[None]
    if net.control in ("two_way_stop", "yield"):
        prio = (major[:, None] & ~major[None]) | ((major[:, None] == major[None]) & prio)
    elif net.control == "all_way_stop":
        prio = np.zeros_like(prio)
    prio = np.where(veh[:, None] & veh[None], prio, ~veh[:, None] & veh[None])
    return gate, np.asarray(stop_rule, bool), prio, conn_state


def _remaining(flag: np.ndarray) -> np.ndarray:
    """Steps left in the current run of True values, per step. [S] bool -> [S] int."""
    out = np.zeros(len(flag), dtype=np.int64)
    run = 0
    for t in range(len(flag) - 1, -1, -1):
        run = run + 1 if flag[t] else 0
        out[t] = run
    return out
