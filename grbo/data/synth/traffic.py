"""Microscopic traffic on a junction network: IDM car following plus junction rules.

Every moving agent (vehicle, cyclist, pedestrian) drives along one route by arc length ``s``
with an IDM-like longitudinal model; its nearest obstacle is the minimum of (1) the leader on
the same lanes, (2) anything in a short forward corridor (boxes in the agent's frame), (3) its
stop line while it has no permission to enter the junction, and (4) a conflict zone that another
agent occupies. Permission (``go``) is re-decided each step until the agent is within braking
distance of the stop line, then locked: the signal / stop-sign gate must be open, and no
conflicting agent with priority (or already committed) may reach the conflict within the
agent's own clearing time plus its personal critical gap. Pedestrians have priority over
vehicles on crosswalks; equal-priority conflicts go first-come-first-served.

All state is numpy over a pool of N agents, vectorised over agents and agent pairs per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grbo.constants import AgentKind, SignalState
from grbo.data.synth.idm import Drivers, idm_accel, time_to_reach
from grbo.data.synth.routes import STEP, VEHICLE, Routes

DT = 0.1


@dataclass
class Pool:
    """Agents that may appear, [N] each."""

    kind: np.ndarray  # AgentKind
    size: np.ndarray  # [N, 3] length, width, height (m)
    route: np.ndarray  # route index, -1 for parked vehicles
    spawn_step: np.ndarray  # first step it may enter (simulation steps)
    s_init: np.ndarray  # initial arc length along the route
    v_init: np.ndarray  # initial speed, m/s
    d_mean: np.ndarray  # mean lateral offset from the route (m, left positive)
    park_pose: np.ndarray  # [N, 3] x, y, heading of parked vehicles


@dataclass
class Tracks:
    """Simulated states at the recorded steps: xy [N, T, 2], heading [N, T], speed [N, T],
    active [N, T] bool."""

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    active: np.ndarray


class Simulator:
    """One scene's traffic. ``gate_state`` [R, S_total] holds the SignalState each route sees per
    simulation step (GO everywhere for unsignalized junctions); ``stop_rule`` [R] bool marks
    routes that must come to a full stop before entering; ``prio`` [R, R] route r over route q."""

    def __init__(
        self,
        routes: Routes,
        pool: Pool,
        drivers: Drivers,
        gate_state: np.ndarray,
        stop_rule: np.ndarray,
        prio: np.ndarray,
        rng: np.random.Generator,
    ) -> None:
        self.r, self.p, self.d, self.rng = routes, pool, drivers, rng
        self.gate_state, self.stop_rule, self.prio = gate_state, stop_rule, prio
        n = len(pool.kind)
        self.s = pool.s_init.copy()
        self.v = pool.v_init.copy()
        self.acc = np.zeros(n)
        self.noise = np.zeros(n)
        self.lat = pool.d_mean.copy()
        self.active = np.zeros(n, bool)
        self.done = np.zeros(n, bool)
        self.go = np.zeros(n, bool)
        self.locked = np.zeros(n, bool)
        self.stopped = np.zeros(n, bool)
        self.arrival = np.full(n, np.inf)
        self.moving = pool.route >= 0
        self.rr = np.maximum(pool.route, 0)
        self.length, self.width = pool.size[:, 0], pool.size[:, 1]
        self.ped = pool.kind == AgentKind.PEDESTRIAN
        self.s0 = np.where(self.moving, routes.elem_s0[self.rr], np.inf)
        self.entry = np.where(
            self.moving,
            np.where(routes.kind[self.rr] == VEHICLE, routes.entry_lane[self.rr], -2 - self.rr),
            -1,
        )
        pair = self.moving[:, None] & self.moving[None]
        self.c0 = np.where(pair, routes.conf0[self.rr][:, self.rr], np.nan)
        self.c1 = np.where(pair, routes.conf1[self.rr][:, self.rr], np.nan)
        self.conflict = np.isfinite(self.c0) & np.isfinite(self.c0.T)
        self.prio_ij = prio[self.rr][:, self.rr] & pair
        self.tie = ~self.prio_ij & ~self.prio_ij.T
        self.step_idx = 0

    # ---- geometry ------------------------------------------------------------------------
    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """xy [N, 2] and heading [N] of every agent (parked ones from their fixed pose)."""
        f = np.clip(self.s / STEP, 0, self.r.pts.shape[1] - 1.001)
        i0 = f.astype(int)
        w = (f - i0)[:, None]
        pts = self.r.pts
        xy = pts[self.rr, i0] * (1 - w) + pts[self.rr, i0 + 1] * w
        h = self.r.heading[self.rr, np.minimum(i0 + (w[:, 0] > 0.5), self.r.pts.shape[1] - 1)]
        xy = xy + self.lat[:, None] * np.stack([-np.sin(h), np.cos(h)], 1)
        xy = np.where(self.moving[:, None], xy, self.p.park_pose[:, :2])
        return xy, np.where(self.moving, h, self.p.park_pose[:, 2])

    def _leader_on_route(self, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gap [N] (m, bumper to bumper) and speed [N] of the nearest agent ahead on the same lanes."""
        r = self.r
        k = (self.s[:, None] >= r.lane_off[self.rr]).sum(1) - 1
        lane = r.lane_ids[self.rr, np.maximum(k, 0)]
        s_loc = self.s - r.lane_off[self.rr, np.maximum(k, 0)]
        s_in_i = r.lane_table[self.rr[:, None], lane[None]] + s_loc[None]  # [N, N] j's position along i's route
        gap = s_in_i - self.s[:, None] - (self.length[:, None] + self.length[None]) / 2
        ok = present[:, None] & present[None] & (s_in_i > self.s[:, None]) & self.moving[None]
        np.fill_diagonal(ok, False)
        gap = np.where(ok, gap, np.inf)
        j = gap.argmin(1)
        return gap[np.arange(len(j)), j], self.v[j]

    def _corridor(self, xy: np.ndarray, h: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest box ahead within 20 m inside the agent's swept width: gap [N] m, speed along [N]."""
        c, s = np.cos(h), np.sin(h)
        dx, dy = xy[None, :, 0] - xy[:, None, 0], xy[None, :, 1] - xy[:, None, 1]
        lon = c[:, None] * dx + s[:, None] * dy
        lat = np.abs(c[:, None] * dy - s[:, None] * dx)
        cos_dh = c[:, None] * c[None] + s[:, None] * s[None]  # cos(h_j - h_i) without trig on pairs
        ac, as_ = np.abs(cos_dh), np.sqrt(np.maximum(1.0 - cos_dh * cos_dh, 0.0))
        half_l, half_w = self.length / 2, self.width / 2
        gap = lon - half_l[:, None] - (ac * half_l[None] + as_ * half_w[None])
        ok = (lon > 0) & (lon < 20) & (lat < half_w[:, None] + as_ * half_l[None] + ac * half_w[None] + 0.25)
        ok &= present[:, None] & present[None]
        ok &= ~(self.ped[:, None] & self.ped[None] & (cos_dh < -0.5))  # opposing pedestrian flows pass
        np.fill_diagonal(ok, False)
        gap = np.where(ok, gap, np.inf)
        j = gap.argmin(1)
        rows = np.arange(len(j))
        return gap[rows, j], np.maximum(self.v[j] * cos_dh[rows, j], 0.0)

    # ---- junction logic ------------------------------------------------------------------
    def _gate(self, t: int, front: np.ndarray) -> np.ndarray:
        """[N] bool: the signal / stop-sign rule lets the agent enter now."""
        state = self.gate_state[self.rr, t]
        dist = self.s0 - front
        need = self.v**2 / (2 * np.maximum(dist, 0.1))
        green = (state == SignalState.GO) | (state == SignalState.ARROW_GO)
        amber = (state == SignalState.CAUTION) & (need > self.d.amber_decel)
        thr = np.where(self.d.rolling_stop, 1.5, 0.25)
        self.stopped |= self.stop_rule[self.rr] & (self.v < thr) & (dist < 3.0) & (dist > -1.0)
        return (green | amber) & (~self.stop_rule[self.rr] | self.stopped)

    @np.errstate(invalid="ignore")
    def _decide(self, t: int, present: np.ndarray) -> None:
        front = self.s + self.length / 2
        undecided = present & self.moving & ~self.locked & np.isfinite(self.s0)
        dist = self.s0 - front
        self.arrival = np.where(undecided & (dist < 12) & ~np.isfinite(self.arrival), t, self.arrival)
        gate = self._gate(t, front)
        wants = gate & present & (dist < 12)
        vmax = np.maximum(self.d.v0, 1.0)
        d_enter = self.c0.T - (self.s + self.length / 2)[None]  # [i, j]: j's distance to its conflict with i
        eta_j = time_to_reach(d_enter, self.v[None], self.d.a_max[None], vmax[None])
        d_exit = self.c1 + self.length[:, None] / 2 + 1.0 - self.s[:, None]
        eta_i = time_to_reach(d_exit, self.v[:, None], self.d.a_max[:, None], vmax[:, None])
        cleared = (self.s - self.length / 2)[None] > self.c1.T + 0.5
        in_zone = (d_enter < 0) & ~cleared
        # A strict order per pair: static priority, then arrival time, then index.
        n = len(self.s)
        earlier = (self.arrival[None] < self.arrival[:, None]) | (
            (self.arrival[None] == self.arrival[:, None]) & (np.arange(n)[None] < np.arange(n)[:, None])
        )
        j_prio = self.prio_ij.T | (self.tie & earlier)
        live = self.conflict & present[None] & ~cleared
        committed = self.go[None] & (self.locked[None] | j_prio)
        gap = self.d.gap * np.exp(self.rng.normal(0.0, 0.15, n))  # noisy gap acceptance per decision
        block = live & (
            in_zone
            | (committed & (eta_j < eta_i + gap[:, None]))
            | (self.tie & j_prio & wants[None] & ~self.go[None])
        )
        np.fill_diagonal(block, False)
        go = gate & ~block.any(1)
        new = go & ~self.go
        clash = new[:, None] & new[None] & live & j_prio
        np.fill_diagonal(clash, False)
        go &= ~clash.any(1)
        self.go = np.where(undecided, go, self.go)
        brake = self.v**2 / (2 * 4.0) + 0.5
        self.locked |= undecided & ((self.go & (dist < brake)) | (dist < -0.5))

    @np.errstate(invalid="ignore")
    def _obstacle(self, present: np.ndarray, xy: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gap, vlead = self._leader_on_route(present)
        g2, v2 = self._corridor(xy, h, present)
        front = self.s + self.length / 2
        # The IDM keeps its jam distance s0 to an obstacle; add it back so the stop is ~0.8 m before the line.
        to_line = self.s0 - front
        stop = np.where(
            ~self.locked & ~self.go & np.isfinite(self.s0) & (to_line > -0.5),
            to_line - 0.8 + self.d.s0,
            np.inf,
        )
        cleared = (self.s - self.length / 2)[None] > self.c1.T + 0.5
        j_in = present[None] & ((self.s + self.length / 2)[None] > self.c0.T)
        zone_gap = np.where(self.conflict & j_in & ~cleared, self.c0 - 0.8 - front[:, None], np.inf)
        zone_gap = np.where(zone_gap < -0.3, np.inf, zone_gap).min(1)
        gaps = np.stack([gap, g2, stop, zone_gap])
        speeds = np.stack([vlead, v2, np.zeros_like(gap), np.zeros_like(gap)])
        k = gaps.argmin(0)
        idx = np.arange(len(k))
        return gaps[k, idx], speeds[k, idx]

    # ---- one step ------------------------------------------------------------------------
    def _spawn(self, t: int) -> None:
        cand = ~self.active & ~self.done & (self.p.spawn_step <= t)
        if not cand.any():
            return
        first = cand & (self.p.spawn_step == t) & (self.p.s_init > 0)
        self.active |= first  # agents placed along their route at the start
        cand &= ~first
        occupied = self.active & self.moving & (self.s - self.length / 2 < 14.0)
        blocked = (self.entry[cand][:, None] == self.entry[occupied][None]).any(1)
        ids = np.flatnonzero(cand)[~blocked]
        _, first_per_lane = np.unique(self.entry[ids], return_index=True)
        ids = ids[first_per_lane]
        self.active[ids] = True

    def step(self, t: int, pose: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Advance all agents by DT. ``pose`` = ``self.poses()`` if the caller has it already."""
        self._spawn(t)
        present = self.active
        xy, h = self.poses() if pose is None else pose
        if t % 2 == 0:  # drivers re-decide at 5 Hz
            self._decide(t, present)
        gap, vlead = self._obstacle(present, xy, h)
        vlim = self.r.vlim[self.rr, np.clip((self.s / STEP).astype(int), 0, self.r.vlim.shape[1] - 1)]
        v0 = np.minimum(self.d.v0, vlim)
        cmd = idm_accel(self.v, v0, gap, self.v - vlead, self.d)
        lag = np.where(cmd < self.acc, self.d.tau * 0.5, self.d.tau)
        acc = self.acc + (cmd - self.acc) * np.minimum(1.0, DT / lag)
        acc = np.where(cmd < -3.0, np.minimum(acc, cmd), acc)  # emergencies skip the lag
        self.noise = 0.9 * self.noise + self.rng.normal(0, 0.06, len(acc)) * ~self.ped
        acc = np.clip(acc + self.noise * (self.v > 0.5), -7.5, self.d.a_max * 1.2)
        # Drivers at a standstill wait until the gap has opened by a metre (no creeping).
        hold = (self.v < 0.2) & (gap < self.d.s0 + 1.0) & (acc > 0)
        acc = np.where(hold, 0.0, acc)
        v_new = np.maximum(self.v + acc * DT, 0.0)
        v_new = np.where(hold | (v_new < 0.05) & (acc < 0), 0.0, v_new)
        mv = present & self.moving
        self.s = np.where(mv, self.s + (self.v + v_new) / 2 * DT, self.s)
        self.v = np.where(mv, v_new, self.v)
        self.acc = np.where(mv, acc, self.acc)
        sig = np.where(self.ped, 0.02, 0.03)
        sig = sig * np.minimum(self.v / 3.0, 1.0)  # lateral drift needs motion: standing agents stay put
        self.lat += np.where(
            mv,
            (self.p.d_mean - self.lat) * DT / 3.0 * np.minimum(self.v, 1.0)
            + self.rng.normal(0, 1, len(acc)) * sig,
            0,
        )
        gone = mv & (self.s >= self.r.length[self.rr] - 0.5)
        self.done |= gone
        self.active &= ~gone

    # ---- compaction: run windows of steps on the agents that can be present ---------------
    _STATE = ("s", "v", "acc", "noise", "lat", "active", "done", "go", "locked", "stopped", "arrival")
    _CONST = ("moving", "rr", "length", "width", "ped", "s0", "entry")
    _PAIR = ("c0", "c1", "conflict", "prio_ij", "tie")

    def _subset(self, idx: np.ndarray) -> Simulator:
        sub = object.__new__(Simulator)
        sub.r, sub.rng, sub.gate_state, sub.stop_rule, sub.prio = (
            self.r,
            self.rng,
            self.gate_state,
            self.stop_rule,
            self.prio,
        )
        sub.p = Pool(**{k: getattr(self.p, k)[idx] for k in Pool.__dataclass_fields__})
        sub.d = Drivers(**{k: getattr(self.d, k)[idx] for k in Drivers.__dataclass_fields__})
        for k in self._STATE + self._CONST:
            setattr(sub, k, getattr(self, k)[idx].copy())
        for k in self._PAIR:
            setattr(sub, k, getattr(self, k)[np.ix_(idx, idx)])
        return sub

    def run(self, warmup: int, steps: int, window: int = 10) -> Tracks:
        """Simulate ``warmup`` unrecorded steps, then record ``steps`` steps. Every ``window`` steps
        the agents that exist or may spawn soon are gathered into a compact sub-simulation."""
        n = len(self.s)
        out = Tracks(
            np.zeros((n, steps, 2)), np.zeros((n, steps)), np.zeros((n, steps)), np.zeros((n, steps), bool)
        )
        total = warmup + steps
        for w0 in range(0, total, window):
            live = np.flatnonzero(~self.done & (self.active | (self.p.spawn_step < w0 + window)))
            sub = self._subset(live)
            for t in range(w0, min(w0 + window, total)):
                xy, h = sub.poses()
                if t >= warmup:
                    k = t - warmup
                    out.xy[live, k], out.heading[live, k], out.speed[live, k] = xy, h, sub.v
                    out.active[live, k] = sub.active
                sub.step(t, (xy, h))
            for k in self._STATE:
                getattr(self, k)[live] = getattr(sub, k)
        out.speed[~self.moving] = 0.0
        return out
