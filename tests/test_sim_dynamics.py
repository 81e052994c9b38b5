"""grbo.sim.dynamics: bicycle arcs, delta model, inverse dynamics."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.sim.dynamics import (
    AgentState,
    bicycle_rollout,
    bicycle_step,
    delta_step,
    inverse_bicycle,
    inverse_delta,
)
from grbo.sim.progress import project_on_route, route_progress


def test_bicycle_constant_curvature_follows_a_circle():
    # 10 m/s on a 20 m radius circle (curvature 0.05): after T steps the heading is v T dt / R and
    # the position is on the circle centred at (0, 20)
    state = AgentState(
        torch.zeros(1, 2, dtype=torch.float64),
        torch.zeros(1, dtype=torch.float64),
        torch.full((1,), 10.0, dtype=torch.float64),
    )
    out = bicycle_rollout(
        state, torch.zeros(1, 40, dtype=torch.float64), torch.full((1, 40), 0.05, dtype=torch.float64)
    )
    radius = torch.linalg.vector_norm(out.xy - torch.tensor([0.0, 20.0], dtype=torch.float64), dim=-1)
    assert radius.max().item() == pytest.approx(20.0, abs=1e-9) and radius.min().item() == pytest.approx(
        20.0, abs=1e-9
    )
    theta = 10.0 * 40 * 0.1 / 20.0  # 2 rad
    assert out.xy[0, -1].tolist() == pytest.approx([20 * math.sin(theta), 20 * (1 - math.cos(theta))])
    assert out.heading[0, -1].item() == pytest.approx(theta)


def test_bicycle_straight_line_with_acceleration():
    s = bicycle_step(
        AgentState(torch.tensor([1.0, 2.0]), torch.tensor(math.pi / 2), torch.tensor(4.0)),
        torch.tensor(2.0),
        torch.tensor(0.0),
        dt=0.5,
    )
    assert s.xy.tolist() == pytest.approx([1.0, 2.0 + 4 * 0.5 + 0.5 * 2 * 0.25])
    assert s.speed.item() == pytest.approx(5.0)


def test_inverse_then_forward_reproduces_the_trajectory():
    g = torch.Generator().manual_seed(0)
    acc = torch.randn(3, 30, generator=g, dtype=torch.float64)
    curv = torch.randn(3, 30, generator=g, dtype=torch.float64) * 0.02
    start = AgentState(
        torch.randn(3, 2, generator=g, dtype=torch.float64),
        torch.zeros(3, dtype=torch.float64),
        torch.full((3,), 8.0, dtype=torch.float64),
    )
    fwd = bicycle_rollout(start, acc, curv)
    xy = torch.cat([start.xy[:, None], fwd.xy], 1)
    heading = torch.cat([start.heading[:, None], fwd.heading], 1)
    a2, c2 = inverse_bicycle(xy, heading, start.speed)
    again = bicycle_rollout(start, a2, c2)
    assert (again.xy - fwd.xy).abs().max().item() < 1e-2
    assert torch.allclose(a2, acc, atol=1e-6) and torch.allclose(c2, curv, atol=1e-8)


def test_delta_model_round_trip():
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.5, 1.0], [1.0, 2.0]])
    heading = torch.tensor([0.0, 0.5, 1.5, 2.5])
    d, dh = inverse_delta(xy, heading)
    p, h = xy[0], heading[0]
    for k in range(3):
        p, h = delta_step(p, h, d[k], dh[k])
        assert p.tolist() == pytest.approx(xy[k + 1].tolist(), abs=1e-6)
        assert h.item() == pytest.approx(heading[k + 1].item(), abs=1e-6)


def test_route_progress_and_lateral_offset():
    route = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, lat = project_on_route(torch.tensor([[5.0, 1.0], [11.0, 4.0]]), route)
    assert s.tolist() == pytest.approx([5.0, 14.0]) and lat.tolist() == pytest.approx([1.0, -1.0])
    traj = torch.tensor([[[1.0, 0.5], [6.0, -0.5], [10.5, 3.0]]])
    assert route_progress(traj, route).tolist() == pytest.approx([12.0])
    valid = torch.tensor([[True, True, False]])
    assert route_progress(traj, route, valid).tolist() == pytest.approx([5.0])
