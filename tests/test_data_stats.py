"""Scene statistics: the box overlap test on hand-made cases, and the figures of the real scenes."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from grbo.data.stats import _overlapping_agents, boxes_overlap, scene_stats
from grbo.data.womd import read_scenarios
from grbo.geometry import box_corners

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


def _box(x, y, h, length=4.0, width=2.0):
    t = torch.tensor
    return box_corners(
        t([x, y], dtype=torch.float64),
        t(h, dtype=torch.float64),
        t(length, dtype=torch.float64),
        t(width, dtype=torch.float64),
    )[None]


def test_box_overlap_cases():
    a = _box(0, 0, 0)
    assert boxes_overlap(a, _box(3.9, 0, 0)).item()  # 0.1 m overlap along x
    assert not boxes_overlap(a, _box(4.0, 0, 0)).item()  # touching edges do not overlap
    assert not boxes_overlap(a, _box(4.01, 0, 0)).item()
    # a 4 x 2 box rotated by 45 deg reaches (half length + half width) * cos(45 deg) along x
    reach = (2.0 + 1.0) / math.sqrt(2)
    assert boxes_overlap(a, _box(2.0 + reach - 0.01, 0, math.pi / 4)).item()
    assert not boxes_overlap(a, _box(2.0 + reach + 0.01, 0, math.pi / 4)).item()
    # a cross: two thin boxes crossing at right angles overlap though no corner is inside the other
    assert boxes_overlap(_box(0, 0, 0, 10, 0.5), _box(0, 0, math.pi / 2, 10, 0.5)).item()


def test_overlapping_agents_over_time():
    xy = torch.tensor(
        [[[0.0, 0.0], [0.0, 0.0]], [[10.0, 0.0], [3.0, 0.0]], [[50.0, 0.0], [3.5, 0.0]]], dtype=torch.float64
    )  # [A=3, T=2, 2]
    heading = torch.zeros(3, 2, dtype=torch.float64)
    size = torch.tensor([[4.0, 2.0, 1.5]] * 3, dtype=torch.float64)
    valid = torch.tensor([[True, True], [True, True], [True, False]])
    # step 1: agent 1 at x=3 overlaps agent 0; agent 2 at 3.5 is invalid there
    assert _overlapping_agents(xy, heading, size, valid).tolist() == [True, True, False]


@pytest.mark.skipif(not (WOMD / "manifest.json").exists(), reason="shared WOMD scenes absent")
def test_real_scene_statistics():
    scenes = list(read_scenarios(WOMD))
    st = scene_stats(scenes)
    assert st["num_scenes"] == 17 and st["num_agents"] == 1042
    assert st["agents_per_scene"]["all"]["max"] == 257 and st["agents_per_scene"]["vehicle"]["max"] == 189
    assert st["map_features"]["total"]["lane"] == sum(
        [199, 114, 218, 81, 85, 342, 207, 338, 76, 149, 202, 76, 333, 61, 37, 73, 76]
    )
    assert st["log_collision_share"] == round(96 / 1042, 4)  # mostly pedestrians walking in groups
    assert (
        st["log_collision_share_by_kind"]["pedestrian"] > 0.4 > st["log_collision_share_by_kind"]["vehicle"]
    )
    assert 0 < st["speed_mps"]["pedestrian"]["p50"] < 2.0 < st["speed_mps"]["vehicle"]["p90"]
    ts = st["turn_shares"]
    assert ts["moving_vehicles"] == 235 and abs(ts["straight"] + ts["left"] + ts["right"] - 1) < 1e-3
    assert 0.5 < st["near_moving_share"] < 0.8
    try:
        from grbo.sim.collision import any_overlap
    except ImportError:
        return
    for s in scenes[:6]:  # agrees with the simulator's collision check
        a = s.agents
        xy = a.xyz[0, ..., :2].double()
        xy = xy - xy[a.valid[0]].mean(0)
        mine = _overlapping_agents(xy, a.heading[0].double(), a.size[0].double(), a.valid[0])
        ref = any_overlap(
            xy.transpose(0, 1), a.heading[0].double().T, a.size[0, None, :, :2].double(), a.valid[0].T
        ).any(0)
        assert torch.equal(mine, ref)
