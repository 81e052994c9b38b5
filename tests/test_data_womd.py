"""WOMD reader / writer on the 17 shared real scenes, against their manifest."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import fields
from pathlib import Path

import pytest
import torch

from grbo.constants import AgentKind, LinkKind, MapKind
from grbo.data import womd_proto as P
from grbo.data.tfrecord import iter_records
from grbo.data.womd import (
    read_scenarios,
    scenario_from_bytes,
    scenario_from_proto,
    scenario_to_bytes,
    scenario_to_proto,
    write_scenarios,
)
from grbo.data.womd_proto import _ENUMS

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
pytestmark = pytest.mark.skipif(not (WOMD / "manifest.json").exists(), reason="shared WOMD scenes absent")

_AGENT = {
    "vehicle": AgentKind.VEHICLE,
    "pedestrian": AgentKind.PEDESTRIAN,
    "cyclist": AgentKind.CYCLIST,
    "other": AgentKind.OTHER,
}
_MAPK = {
    "lane": MapKind.LANE,
    "road_line": MapKind.ROAD_LINE,
    "road_edge": MapKind.ROAD_EDGE,
    "stop_sign": MapKind.STOP_SIGN,
    "crosswalk": MapKind.CROSSWALK,
    "speed_bump": MapKind.SPEED_BUMP,
    "driveway": MapKind.DRIVEWAY,
}


@pytest.fixture(scope="module")
def manifest() -> dict:
    return {m["file"]: m for m in json.loads((WOMD / "manifest.json").read_text())["scenarios"]}


@pytest.fixture(scope="module")
def scenes() -> dict:
    return {Path(s.extras["source"]).name: s for s in read_scenarios(WOMD)}


def assert_same(a, b) -> None:
    assert a.scenario_id == b.scenario_id
    for group in ("agents", "map", "signals"):
        for f in fields(getattr(a, group)):
            x, y = getattr(getattr(a, group), f.name), getattr(getattr(b, group), f.name)
            assert x.dtype == y.dtype and x.shape == y.shape, f"{group}.{f.name}"
            assert torch.equal(x, y), f"{group}.{f.name} differs"


def test_all_17_load_and_match_manifest(manifest, scenes):
    assert sorted(scenes) == sorted(manifest)
    for name, m in manifest.items():
        s = scenes[name].validate()
        a = s.agents
        assert s.scenario_id == (m["scenario_id"],)
        assert a.xyz.shape[1] == m["num_tracks"]
        kinds = Counter(a.kind[0].tolist())
        for label, kind in _AGENT.items():
            assert kinds.get(int(kind), 0) == m["tracks_by_type"][label] + (
                m["tracks_by_type"]["unset"] if label == "other" else 0
            ), name
        mk = Counter(s.map.kind[0].tolist())
        for label, kind in _MAPK.items():
            assert mk.get(int(kind), 0) == m["map_features_by_kind"][label], (name, label)
        assert int(s.sdc_index[0]) == m["sdc_track_index"]
        assert int(a.object_id[0, m["sdc_track_index"]]) == m["sdc_track_id"]
        assert sorted(torch.nonzero(a.to_predict[0]).flatten().tolist()) == sorted(m["tracks_to_predict"])
        assert sorted(a.object_id[0][a.of_interest[0]].tolist()) == sorted(m["objects_of_interest"])
        assert s.signals.lane.shape[1] == m["num_signal_controlled_lanes"]
        steps = torch.nonzero(s.signals.valid[0].any(0)).flatten().tolist()
        assert steps == m["traffic_light_time_indices"]
        for key, kind, enum in (
            ("lane_types", MapKind.LANE, "LaneCenter.LaneType"),
            ("road_line_types", MapKind.ROAD_LINE, "RoadLine.RoadLineType"),
            ("road_edge_types", MapKind.ROAD_EDGE, "RoadEdge.RoadEdgeType"),
        ):
            names = dict((v, k) for k, v in _ENUMS[enum])
            got = Counter(names[t] for t in s.map.type[0][s.map.kind[0] == kind].tolist())
            want = Counter({names[0] if k == "(unset)" else k: v for k, v in m[key].items()})
            assert got == want, (name, key)


def test_dynamic_map_states_and_raw_counts(manifest):
    for name, m in manifest.items():
        data = next(iter_records(WOMD / name)).data
        raw = P.RawScenario.FromString(data)
        assert len(raw.dynamic_map_states) == m["num_dynamic_map_states"]
        assert len(raw.timestamps_seconds) == m["num_timestamps"]


def test_details_of_the_rich_scene(scenes):
    s = scenes["wod_637f20cafde22ff8.tfrecord"]
    # 12 lanes x 91 steps = 1092 lane states, each stop point equals the first point of its lane.
    assert int(s.signals.valid.sum()) == 1092
    first = s.map.points[0][s.map.start[0][s.signals.lane[0]]]
    assert torch.equal(s.signals.stop_point[0], first)
    # single-point polylines (lane 529, road line 131) load with zero direction
    for fid in (529, 131):
        p = int(torch.nonzero(s.map.feature_id[0] == fid)[0, 0])
        assert int(s.map.length[0, p]) == 1
        assert torch.equal(s.map.point_dir[0, s.map.start[0, p]], torch.zeros(2))
    assert (s.map.speed_limit[0][s.map.kind[0] == MapKind.LANE] > 0).any()
    kinds = Counter(s.map.links[0, :, 2].tolist())
    assert kinds[LinkKind.SUCCESSOR] > 0 and kinds[LinkKind.LEFT_NEIGHBOR] > 0
    assert kinds[LinkKind.STOP_SIGN_CONTROLS] > 0
    # link endpoints: successor goes from a lane to a lane
    succ = s.map.links[0][s.map.links[0, :, 2] == LinkKind.SUCCESSOR]
    assert (s.map.kind[0][succ[:, 0]] == MapKind.LANE).all() and (
        s.map.kind[0][succ[:, 1]] == MapKind.LANE
    ).all()
    # size: the current-step box for valid agents
    a = s.agents
    assert (a.size[0][a.valid[0, :, 10]] > 0).all()
    # unit point directions where defined
    norm = s.map.point_dir[0].norm(dim=-1)
    assert ((norm - 1).abs() < 1e-4).float().mean() > 0.99


def test_smart_signals_only_at_step_11(scenes):
    s = scenes["smart_1a146468873b7871.tfrecord"]
    assert s.signals.valid[0, :, 11].all() and int(s.signals.valid.sum()) == 5


def test_round_trip_is_exact(scenes):
    for s in scenes.values():
        assert_same(s, scenario_from_bytes(scenario_to_bytes(s)))


def test_write_read_files_and_proto_api(scenes, tmp_path):
    ordered = [scenes[k] for k in sorted(scenes)]
    n = write_scenarios(tmp_path / "all.tfrecord", ordered)
    assert n == 17
    back = list(read_scenarios(tmp_path / "all.tfrecord"))
    for a, b in zip(ordered, back):
        assert_same(a, b)
    msg = scenario_to_proto(ordered[0])
    assert isinstance(msg, P.Scenario) and len(msg.tracks) == ordered[0].agents.xyz.shape[1]
    assert_same(ordered[0], scenario_from_proto(msg))
