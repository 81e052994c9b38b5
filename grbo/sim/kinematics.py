"""Finite-difference kinematics on the 10 Hz grid: speed, acceleration, jerk, angular rates.

All functions are pure and batched over leading dimensions; time is the last axis. The central
differences follow the WOSAC convention (``f'(t) = (f(t+1) - f(t-1)) / 2 dt``), padded with NaN at
the ends so that the output keeps the input length; headings are differenced on the circle.
Units: metres, radians, seconds.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from grbo.constants import DT


def wrap_pi(angle: Tensor) -> Tensor:
    """Wrap to [-pi, pi) with the same float32 arithmetic as WOSAC: ``(a + pi) % 2pi - pi``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def central_diff(t: Tensor, pad_value: float = float("nan")) -> Tensor:
    """Half the two-step difference along the last axis: ``(t[i+1] - t[i-1]) / 2``.

    t [..., T] -> [..., T]; the first and last entries are ``pad_value``.
    """
    pad = torch.full((*t.shape[:-1], 1), pad_value, dtype=t.dtype, device=t.device)
    return torch.cat([pad, (t[..., 2:] - t[..., :-2]) / 2, pad], -1)


def central_valid(valid: Tensor) -> Tensor:
    """Validity of a central difference: valid[i-1] & valid[i+1]; ends False. [..., T] bool."""
    pad = torch.zeros((*valid.shape[:-1], 1), dtype=torch.bool, device=valid.device)
    return torch.cat([pad, valid[..., 2:] & valid[..., :-2], pad], -1)


def kinematic_validity(valid: Tensor) -> tuple[Tensor, Tensor]:
    """(speed validity, acceleration validity) for central differences of ``valid`` [..., T]."""
    speed_valid = central_valid(valid)
    return speed_valid, central_valid(speed_valid)


def kinematic_features(
    x: Tensor, y: Tensor, z: Tensor, heading: Tensor, dt: float = DT
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """WOSAC kinematic features from positions and headings.

    x, y, z, heading [..., T] (m, rad) -> (linear_speed m/s, linear_acceleration m/s^2,
    angular_speed rad/s, angular_acceleration rad/s^2), each [..., T]. Speeds are NaN at the
    first/last step, accelerations at the first/last two. The acceleration is the change of the
    3D speed magnitude (signed), not the norm of the acceleration vector. Heading differences are
    wrapped after doubling (so a one-step turn up to pi/2 is resolved correctly), as WOSAC does.
    """
    dpos = torch.stack([central_diff(x), central_diff(y), central_diff(z)], 0)
    speed = torch.linalg.vector_norm(dpos, dim=0) / dt
    accel = central_diff(speed) / dt
    dh_step = wrap_pi(central_diff(heading) * 2) / 2
    d2h_step = wrap_pi(central_diff(dh_step) * 2) / 2
    return speed, accel, dh_step / dt, d2h_step / (dt * dt)


def planar_speed(xy: Tensor, dt: float = DT) -> Tensor:
    """Speed from central differences of positions. xy [..., T, 2] -> [..., T] m/s (NaN ends)."""
    return kinematic_features(
        xy[..., 0], xy[..., 1], torch.zeros_like(xy[..., 0]), torch.zeros_like(xy[..., 0]), dt
    )[0]


def velocity(xy: Tensor, dt: float = DT) -> Tensor:
    """Velocity vectors by central differences. xy [..., T, 2] -> [..., T, 2] m/s (NaN ends)."""
    return torch.stack([central_diff(xy[..., 0]), central_diff(xy[..., 1])], -1) / dt


def acceleration(xy: Tensor, dt: float = DT) -> Tensor:
    """Acceleration vectors (second central difference of positions, step 1).

    xy [..., T, 2] -> [..., T, 2] m/s^2: ``(p[i+1] - 2 p[i] + p[i-1]) / dt^2``; NaN at both ends.
    """
    acc = (xy[..., 2:, :] - 2 * xy[..., 1:-1, :] + xy[..., :-2, :]) / (dt * dt)
    pad = torch.full_like(xy[..., :1, :], float("nan"))
    return torch.cat([pad, acc, pad], -2)


def jerk(xy: Tensor, dt: float = DT) -> Tensor:
    """Jerk vectors: central difference of ``acceleration``. xy [..., T, 2] -> [..., T, 2] m/s^3,
    NaN at the first/last two steps."""
    acc = acceleration(xy, dt)
    return torch.stack([central_diff(acc[..., 0]), central_diff(acc[..., 1])], -1) / dt


def yaw_rate(heading: Tensor, dt: float = DT) -> Tensor:
    """Angular speed by wrapped central differences. heading [..., T] -> [..., T] rad/s."""
    return wrap_pi(central_diff(heading) * 2) / 2 / dt
