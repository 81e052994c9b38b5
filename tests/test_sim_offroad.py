"""Hand-computed road-edge cases for grbo.sim.offroad (WOSAC signed distance)."""

from __future__ import annotations

import pytest
import torch

from grbo.sim.offroad import (
    box_distance_to_road_edge,
    road_edges_from_polylines,
    signed_distance_to_road_edges,
)


def edges_square():
    # counter-clockwise square road of side 20: the road is inside (left of each edge)
    pts = torch.tensor(
        [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [20.0, 20.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 0.0]]
    )
    return road_edges_from_polylines([pts])


def test_points_inside_and_outside_a_closed_road():
    e = edges_square()
    q = torch.tensor([[10.0, 5.0, 0.0], [10.0, -3.0, 0.0], [25.0, 10.0, 0.0], [-1.0, -1.0, 0.0]])
    d = signed_distance_to_road_edges(q, e)
    assert d.tolist() == pytest.approx([-5.0, 3.0, 5.0, 2**0.5])


def test_box_exactly_on_the_road_edge():
    # a straight edge along +x (road on the left, y > 0); a 4 x 2 box centred at y = 1 touches it
    edge = road_edges_from_polylines([torch.tensor([[-50.0, 0.0, 0.0], [50.0, 0.0, 0.0]])])
    size = torch.tensor([4.0, 2.0, 1.5])
    d = box_distance_to_road_edge(torch.tensor([0.0, 1.0, 0.75]), torch.tensor(0.0), size, edge)
    assert d.item() == pytest.approx(0.0, abs=1e-6) and not bool(d > 0)
    d_in = box_distance_to_road_edge(torch.tensor([0.0, 3.0, 0.75]), torch.tensor(0.0), size, edge)
    d_out = box_distance_to_road_edge(torch.tensor([0.0, 0.5, 0.75]), torch.tensor(0.0), size, edge)
    assert d_in.item() == pytest.approx(-2.0) and d_out.item() == pytest.approx(0.5)
    # rotated by 90 deg the box is 4 m along y: centre y = 3 puts its back corners 1 m inside
    d_rot = box_distance_to_road_edge(torch.tensor([0.0, 3.0, 0.75]), torch.tensor(torch.pi / 2), size, edge)
    assert d_rot.item() == pytest.approx(-1.0, abs=1e-5)


def test_invalid_boxes_get_the_official_fill_value():
    e = edges_square()
    d = box_distance_to_road_edge(
        torch.zeros(2, 3), torch.zeros(2), torch.tensor([4.0, 2.0, 1.5]), e, valid=torch.tensor([True, False])
    )
    assert d[1].item() == -1e10


def test_z_stretch_picks_the_edge_at_the_right_level():
    # two edges at the same xy: one 6 m above. A point on the lower road (1 m from the lower edge)
    # must use the lower edge even though the upper one (road on its other side) is as close in xy.
    low = torch.tensor([[-50.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    high = torch.tensor([[50.0, 0.5, 6.0], [-50.0, 0.5, 6.0]])
    e = road_edges_from_polylines([high, low])
    d = signed_distance_to_road_edges(torch.tensor([[0.0, 1.0, 0.0]]), e)
    assert d.item() == pytest.approx(-1.0)


def test_broad_phase_equals_brute_force_on_a_long_wiggly_edge():
    g = torch.Generator().manual_seed(1)
    x = torch.linspace(0, 500, 1200)
    pts = torch.stack([x, 5 * torch.sin(x / 7), torch.zeros_like(x)], -1)
    e = road_edges_from_polylines([pts, pts[:300] + torch.tensor([0.0, 30.0, 0.0])])
    q = torch.cat(
        [
            torch.rand(3000, 1, generator=g) * 520 - 10,
            torch.rand(3000, 1, generator=g) * 80 - 30,
            torch.zeros(3000, 1),
        ],
        -1,
    )
    d = signed_distance_to_road_edges(q, e)
    # brute force: planar distance to every segment
    s, v = e.start[None, :, :2], (e.end - e.start)[None, :, :2]
    u = q[:, None, :2] - s
    tt = ((u * v).sum(-1) / (v * v).sum(-1)).clamp(0, 1)
    brute = torch.linalg.vector_norm(u - v * tt[..., None], dim=-1).amin(1)
    assert torch.allclose(d.abs(), brute, atol=1e-4)
