"""Scene classification on hand-made routes (grbo.plan.scenes)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from grbo.errors import DataError
from grbo.plan.fixtures import arc_path, four_way_scene, scenario_from_arrays
from grbo.plan.scenes import classify_scene, heading_change, load_scene_list, save_scene_list, select_scenes


@pytest.mark.parametrize("turn, kind, dh", [("straight", "straight", 0.0), ("right", "right_turn", -90.0),
                                           ("left", "left_turn", 90.0)])
def test_four_way_manoeuvres_and_unprotected(turn, kind, dh):
    info = classify_scene(four_way_scene(turn))
    assert info.scene_type == kind
    assert info.heading_change_deg == pytest.approx(dh, abs=0.01)
    # 6 m/s for 8 s
    assert info.route_length_m == pytest.approx(48.0, abs=0.05)
    assert info.at_junction and not info.signalized and info.unprotected


def test_a_signal_on_the_ego_lane_makes_it_protected():
    info = classify_scene(four_way_scene("straight", signalized=True))
    assert info.at_junction and info.signalized and not info.unprotected


def _single_road(xy, heading, speed_lane=True):
    line = np.linspace(-100, 100, 201)
    lanes = [np.stack([line, np.full_like(line, 0.0)], 1)] if speed_lane else []
    return scenario_from_arrays(xy[None], heading[None], np.ones((1, 91), bool), lanes=lanes)


def test_straight_road_without_crossing_lanes_is_not_a_junction():
    xy, h = arc_path((-30.0, 0.0), 0.0, 8.0, 0.0)
    info = classify_scene(_single_road(xy, h))
    assert info.scene_type == "straight" and not info.at_junction and not info.unprotected


def test_waiting_car_is_other_and_wrapping_heading_is_unwrapped():
    xy, h = arc_path((0.0, 0.0), 0.0, 0.5, 0.0)  # 4 m in 8 s: below min_route_m = 10
    assert classify_scene(_single_road(xy, h)).scene_type == "other"
    # heading crossing +-pi: from 3.1 to -3.1 rad is +0.083 rad, not -6.2
    assert heading_change(torch.tensor([3.1, -3.1])) == pytest.approx(2 * math.pi - 6.2, abs=1e-6)


def test_select_and_round_trip_scene_list(tmp_path):
    scenes = [four_way_scene("straight"), four_way_scene("right"), four_way_scene("left"),
              four_way_scene("straight", signalized=True, scenario_id="sig")]
    sel = select_scenes(scenes)
    assert sel["straight"] == ["four_way_straight"] and sel["right_turn"] == ["four_way_right"]
    assert sel["scenes"]["sig"]["signalized"] is True
    path = save_scene_list(tmp_path / "scenes.json", sel, source="fixtures")
    assert json.loads(path.read_text())["meta"] == {"source": "fixtures"}
    back = load_scene_list(path)
    assert back["straight"] == ["four_way_straight"] and back["right_turn"] == ["four_way_right"]
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataError, match="bad.json"):
        load_scene_list(tmp_path / "bad.json")


def test_lane_boundaries_are_not_forks_but_a_diverging_lane_is():
    xy, h = arc_path((-30.0, 0.0), 0.0, 8.0, 0.0)  # 64 m straight along y = 0
    a = np.linspace(-100, 0, 101)
    b = np.linspace(0, 100, 101)
    road = [np.stack([a, 0 * a], 1), np.stack([b, 0 * b], 1)]  # two consecutive lane pieces
    plain = scenario_from_arrays(xy[None], h[None], np.ones((1, 91), bool), lanes=road)
    assert not classify_scene(plain).at_junction
    fx = np.linspace(0, 30, 61)
    fork = np.stack([fx, -0.02 * fx**2], 1)  # leaves the route slowly (1.5 m apart at x = 8.7 m)
    forked = scenario_from_arrays(xy[None], h[None], np.ones((1, 91), bool), lanes=road + [fork])
    info = classify_scene(forked)
    assert info.at_junction and info.unprotected and info.scene_type == "straight"
