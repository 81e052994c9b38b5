"""grbo.sim.kinematics on hand-computed trajectories."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.sim.kinematics import acceleration, jerk, kinematic_features, kinematic_validity, velocity


def test_constant_acceleration_speed_and_acceleration():
    t = torch.arange(20, dtype=torch.float64) * 0.1
    x = 0.5 * 2.0 * t**2 + 3.0 * t  # v = 3 + 2t, a = 2
    zero = torch.zeros_like(x)
    speed, accel, ang, ang_acc = kinematic_features(x, zero, zero, zero)
    assert math.isnan(speed[0]) and math.isnan(speed[-1]) and math.isnan(accel[1])
    assert speed[1:-1].tolist() == pytest.approx((3 + 2 * t[1:-1]).tolist())
    assert accel[2:-2].tolist() == pytest.approx([2.0] * 16)
    assert ang[1:-1].abs().max().item() == 0.0
    assert acceleration(torch.stack([x, zero], -1))[1:-1, 0].tolist() == pytest.approx([2.0] * 18)
    assert jerk(torch.stack([x, zero], -1))[2:-2].abs().max().item() < 1e-9


def test_heading_wraps_across_pi():
    h = torch.tensor([3.0, 3.1, -3.1, -3.0])  # turning left at about 1 rad/s
    _, _, ang, _ = kinematic_features(torch.zeros(4), torch.zeros(4), torch.zeros(4), h)
    expected = (2 * math.pi - 6.1) / 2 / 0.1  # h[i+1] - h[i-1] = -6.1 rad, i.e. +0.183 rad
    assert ang[1].item() == pytest.approx(expected, rel=1e-4) and ang[2].item() == pytest.approx(
        expected, rel=1e-4
    )


def test_validity_masks():
    v = torch.tensor([True, True, True, False, True, True, True])
    speed_valid, accel_valid = kinematic_validity(v)
    assert speed_valid.tolist() == [False, True, False, True, False, True, False]
    assert accel_valid.tolist() == [False, False, True, False, True, False, False]
    assert velocity(torch.zeros(5, 2)).shape == (5, 2)
