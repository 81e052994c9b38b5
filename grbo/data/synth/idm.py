"""Driver models: sampled heterogeneous parameters and the Intelligent Driver Model (IDM).

All functions act on numpy arrays over agents [N] (one simulation step at a time), SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grbo.constants import AgentKind


@dataclass
class Drivers:
    """Per-agent behaviour parameters, [N] each."""

    v0: np.ndarray  # desired speed, m/s
    headway: np.ndarray  # IDM time headway T, s
    s0: np.ndarray  # IDM jam distance, m
    a_max: np.ndarray  # IDM maximum acceleration, m/s^2
    b: np.ndarray  # IDM comfortable deceleration, m/s^2
    tau: np.ndarray  # reaction lag of the acceleration command, s
    gap: np.ndarray  # extra time gap demanded at junction conflicts, s
    amber_decel: np.ndarray  # stops at amber if the needed deceleration is below this, m/s^2
    rolling_stop: np.ndarray  # bool, treats "slower than 1.5 m/s" as having stopped at a stop sign


def sample_drivers(kind: np.ndarray, speed_limit: float, rng: np.random.Generator) -> Drivers:
    """Draw behaviour per agent from type-specific ranges. kind [N] AgentKind -> Drivers."""
    n = len(kind)
    ped, cyc = kind == AgentKind.PEDESTRIAN, kind == AgentKind.CYCLIST
    u = lambda lo, hi: rng.uniform(lo, hi, n)  # noqa: E731
    v0 = speed_limit * np.clip(rng.normal(1.0, 0.1, n), 0.75, 1.25)
    v0 = np.where(cyc, u(3.5, 6.5), np.where(ped, u(1.0, 1.7), v0))
    headway = np.where(ped, u(0.4, 0.8), np.where(cyc, u(0.8, 1.4), u(1.0, 1.9)))
    s0 = np.where(ped, u(0.6, 1.0), np.where(cyc, u(1.2, 2.0), u(1.8, 3.2)))
    a_max = np.where(ped, u(0.6, 1.2), np.where(cyc, u(0.6, 1.2), u(1.1, 2.2)))
    b = np.where(ped, u(1.0, 1.5), u(1.6, 2.8))
    tau = np.where(ped, u(0.2, 0.5), u(0.3, 1.0))
    gap = np.where(ped, u(1.0, 2.5), rng.lognormal(np.log(1.6), 0.35, n))
    amber_decel = u(2.0, 4.5)
    rolling = rng.random(n) < 0.12
    return Drivers(v0, headway, s0, a_max, b, tau, gap, amber_decel, rolling)


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, dv: np.ndarray, d: Drivers) -> np.ndarray:
    """IDM acceleration. v, v0 [N] m/s; gap [N] m to the nearest obstacle (inf: none); dv [N] m/s
    closing speed (own minus obstacle speed) -> [N] m/s^2 (unclipped)."""
    v0 = np.maximum(v0, 0.1)
    s_star = d.s0 + np.maximum(0.0, v * d.headway + v * dv / (2.0 * np.sqrt(d.a_max * d.b)))
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
    return d.a_max * (1.0 - (v / v0) ** 4 - inter)


def time_to_reach(dist: np.ndarray, v: np.ndarray, a: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """Time to cover ``dist`` metres starting at speed v, accelerating at a up to vmax. [...] -> [...] s."""
    dist = np.maximum(dist, 0.0)
    vmax = np.maximum(vmax, v + 1e-3)
    t1 = (vmax - v) / a
    d1 = (v + vmax) / 2 * t1
    t_acc = (-v + np.sqrt(v * v + 2 * a * dist)) / a
    return np.where(dist <= d1, t_acc, t1 + (dist - d1) / vmax)
