"""Continuous-action dynamics for log replay and non-learned agents (10 Hz grid).

Token transitions (the learned agents) are ``grbo.tokens.match.detokenize``; this module gives
the two continuous models and their inverses:

- delta model: the action is the displacement and heading change in the agent's own frame;
- kinematic bicycle (unicycle-with-curvature) model: the action is (acceleration m/s^2,
  curvature 1/m); within a step the agent moves on a circular arc at constant curvature with
  speed changing linearly, integrated exactly (no Euler drift).

Shapes are ``[..., A]`` for states (any leading dims such as [B, G]); sequences add a time axis
``[..., A, T]``. Scene frame, metres, radians, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import DT
from grbo.geometry import rotate, wrap_angle


@dataclass(frozen=True)
class AgentState:
    """Planar agent state: xy [..., 2] (m), heading [...] (rad), speed [...] (m/s, signed)."""

    xy: Tensor
    heading: Tensor
    speed: Tensor


def delta_step(
    xy: Tensor, heading: Tensor, delta_local: Tensor, delta_heading: Tensor
) -> tuple[Tensor, Tensor]:
    """Delta model: xy [..., 2], heading [...], delta_local [..., 2] (agent frame at the step
    start), delta_heading [...] -> (new xy, new heading wrapped to [-pi, pi))."""
    return xy + rotate(delta_local, heading), wrap_angle(heading + delta_heading)


def inverse_delta(xy: Tensor, heading: Tensor) -> tuple[Tensor, Tensor]:
    """Delta actions that reproduce a trajectory. xy [..., T, 2], heading [..., T]
    -> (delta_local [..., T-1, 2], delta_heading [..., T-1])."""
    d = rotate(xy[..., 1:, :] - xy[..., :-1, :], -heading[..., :-1])
    return d, wrap_angle(heading[..., 1:] - heading[..., :-1])


def _arc(distance: Tensor, turn: Tensor) -> Tensor:
    """Displacement [..., 2] in the start frame after ``distance`` along an arc turning by ``turn``."""
    small = turn.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(turn), turn)
    fx = torch.where(small, 1 - turn**2 / 6, torch.sin(safe) / safe)
    fy = torch.where(small, turn / 2, (1 - torch.cos(safe)) / safe)
    return torch.stack([distance * fx, distance * fy], -1)


def bicycle_step(state: AgentState, accel: Tensor, curvature: Tensor, dt: float = DT) -> AgentState:
    """One kinematic bicycle step; returns a new state. accel [...] m/s^2, curvature [...] 1/m.

    The distance travelled is ``v dt + a dt^2 / 2`` and the heading turns by curvature times
    that distance; the position follows the arc exactly.
    """
    distance = state.speed * dt + 0.5 * accel * dt * dt
    turn = curvature * distance
    xy = state.xy + rotate(_arc(distance, turn), state.heading)
    return AgentState(xy, wrap_angle(state.heading + turn), state.speed + accel * dt)


def bicycle_rollout(state: AgentState, accel: Tensor, curvature: Tensor, dt: float = DT) -> AgentState:
    """Apply T steps. accel, curvature [..., T] -> AgentState with a time axis: xy [..., T, 2],
    heading [..., T], speed [..., T] (the states after each step)."""
    xs, hs, vs = [], [], []
    for k in range(accel.shape[-1]):  # sequential in time by nature; batched over everything else
        state = bicycle_step(state, accel[..., k], curvature[..., k], dt)
        xs.append(state.xy)
        hs.append(state.heading)
        vs.append(state.speed)
    return AgentState(torch.stack(xs, -2), torch.stack(hs, -1), torch.stack(vs, -1))


def inverse_bicycle(xy: Tensor, heading: Tensor, speed0: Tensor, dt: float = DT) -> tuple[Tensor, Tensor]:
    """Bicycle actions from a trajectory. xy [..., T, 2], heading [..., T], speed0 [...] (speed
    at the first step) -> (accel [..., T-1], curvature [..., T-1]).

    Each step's arc length comes from the chord and the heading change
    (``s = c * (dh/2) / sin(dh/2)``), its curvature is ``dh / s`` and the acceleration is the
    constant one that covers ``s`` in ``dt`` from the previous speed. Exact for trajectories
    the model can produce; for others it is the arc-consistent fit of each step.
    """
    dh = wrap_angle(heading[..., 1:] - heading[..., :-1])
    chord = torch.linalg.vector_norm(xy[..., 1:, :] - xy[..., :-1, :], dim=-1)
    half = dh / 2
    ratio = torch.where(
        half.abs() < 1e-6, 1 + half**2 / 6, half / torch.sin(torch.where(half == 0, 1.0, half))
    )
    forward = (rotate(xy[..., 1:, :] - xy[..., :-1, :], -heading[..., :-1])[..., 0] >= 0).float() * 2 - 1
    dist = chord * ratio * forward
    curvature = torch.where(dist.abs() > 1e-9, dh / torch.where(dist == 0, 1.0, dist), torch.zeros_like(dh))
    accels, v = [], speed0
    for k in range(dist.shape[-1]):
        a = 2 * (dist[..., k] - v * dt) / (dt * dt)
        accels.append(a)
        v = v + a * dt
    return torch.stack(accels, -1), curvature
