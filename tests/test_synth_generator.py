"""The procedural traffic generator: determinism, WOMD layout, map structure, log statistics.

The statistics tests share one set of 40 scenes (seed 2026) and check the ranges documented in
docs/data.md. Generation takes about 0.4 s a scene on one core.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from grbo.constants import CURRENT_INDEX, DT, NUM_STEPS, AgentKind, LinkKind, MapKind, SignalState
from grbo.data.synth import CONTROLS, generate, generate_scene
from grbo.data.synth.checks import (
    lane_link_gaps,
    near_moving_share,
    overlap_pairs,
    overlap_share,
    vehicle_speeds,
)
from grbo.sim.offroad import (
    box_distance_to_road_edge,
    is_offroad,
    scene_road_edges,
    signed_distance_to_road_edges,
)

NUM_SCENES = 40


@pytest.fixture(scope="module")
def scenes():
    return list(generate(NUM_SCENES, seed=2026))


def _arrays(scn):
    return scn.to_numpy()


def test_same_seed_same_scene_and_different_seeds_differ():
    a, b = _arrays(generate_scene(11)), _arrays(generate_scene(11))
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    c = _arrays(generate_scene(12))
    assert c["scenario_id"][0] != a["scenario_id"][0]
    assert a["agents.xyz"].shape != c["agents.xyz"].shape or not np.array_equal(
        a["agents.xyz"], c["agents.xyz"]
    )
    first = next(generate(2, seed=11))
    assert np.array_equal(_arrays(first)["agents.xyz"], a["agents.xyz"])


def test_bad_options_raise():
    with pytest.raises(ValueError, match="unknown option"):
        generate_scene(0, lanes=3)
    with pytest.raises(ValueError, match="control"):
        generate_scene(0, control="roundabout")


def test_scene_layout_is_womd_like(scenes):
    for scn in scenes:
        scn.validate()
        a = scn.agents
        assert a.xyz.shape[:3] == (1, a.mask.shape[1], NUM_STEPS)
        sdc = int(scn.sdc_index[0])
        assert int(a.is_sdc.sum()) == 1 and a.valid[0, sdc].all()
        assert int(a.kind[0, sdc]) == AgentKind.VEHICLE
        sdc_path = (a.xy[0, sdc, -1] - a.xy[0, sdc, 0]).norm()
        assert sdc_path > 8.0
        n_pred = int(a.to_predict.sum())
        assert 1 <= n_pred <= 8 and not a.to_predict[0, sdc]
        assert a.valid[0, a.to_predict[0], CURRENT_INDEX].all()
        assert len(set(a.object_id[0].tolist())) == a.mask.shape[1]
        # invalid steps are zero-filled, as the datatype promises
        assert (a.xyz[~a.valid] == 0).all() and (a.velocity[~a.valid] == 0).all()


def test_agents_enter_and_leave_and_sizes_follow_type(scenes):
    entering = leaving = 0
    for scn in scenes:
        v = scn.agents.valid[0]
        entering += int((~v[:, 0] & v.any(1)).sum())
        leaving += int((v.any(1) & ~v[:, -1]).sum())
        size, kind = scn.agents.size[0], scn.agents.kind[0]
        veh = size[kind == AgentKind.VEHICLE]
        ped = size[kind == AgentKind.PEDESTRIAN]
        assert ((veh[:, 0] >= 3.8) & (veh[:, 0] <= 11.0) & (veh[:, 1] >= 1.7)).all()
        assert ((ped[:, 0] < 1.0) & (ped[:, 1] < 1.0)).all()
    assert entering > 2 * NUM_SCENES and leaving > 2 * NUM_SCENES


def test_velocity_matches_positions(scenes):
    errs = []
    for scn in scenes[:10]:
        a = scn.agents
        ok = a.valid[0, :, :-2] & a.valid[0, :, 1:-1] & a.valid[0, :, 2:]
        fd = (a.xy[0, :, 2:] - a.xy[0, :, :-2]) / (2 * DT)
        errs.append((fd - a.velocity[0, :, 1:-1]).norm(dim=-1)[ok])
    assert torch.cat(errs).max() < 0.05  # float32 rounding of km-scale coordinates


def test_statistics_in_documented_ranges(scenes):
    counts = np.array([int(s.agents.mask.sum()) for s in scenes])
    assert counts.min() >= 12 and counts.max() <= 90 and 25 <= counts.mean() <= 60
    kinds = np.bincount(torch.cat([s.agents.kind[0] for s in scenes]).numpy(), minlength=4)
    assert kinds[AgentKind.VEHICLE] > 0.6 * kinds.sum()
    assert kinds[AgentKind.PEDESTRIAN] > 0 and kinds[AgentKind.CYCLIST] > 0
    speed = np.concatenate([vehicle_speeds(s) for s in scenes])
    p50, p90 = np.percentile(speed, [50, 90])
    assert 0.5 <= p50 <= 7.0 and 6.0 <= p90 <= 15.0 and speed.max() < 25.0
    near = np.mean([near_moving_share(s) for s in scenes])
    assert near > 0.5
    controls = {s.extras["control"] for s in scenes}
    assert controls == set(CONTROLS)
    extent = [np.ptp(s.agents.xy[0][s.agents.valid[0]].numpy(), axis=0).max() for s in scenes]
    assert 80.0 <= np.median(extent) <= 260.0
    centre = np.array([s.agents.xy[0][s.agents.valid[0]].mean(0).numpy() for s in scenes])
    assert np.abs(centre).max() > 500.0  # WOMD-like raw coordinates, not centred on the origin


def test_turning_vehicles_are_common(scenes):
    turns = moving = 0
    for scn in scenes:
        a = scn.agents
        for i in np.flatnonzero((a.kind[0] == AgentKind.VEHICLE).numpy()):
            steps = np.flatnonzero(a.valid[0, i].numpy())
            if (a.xy[0, i, steps[-1]] - a.xy[0, i, steps[0]]).norm() < 15:
                continue
            moving += 1
            dh = float(a.heading[0, i, steps[-1]] - a.heading[0, i, steps[0]])
            turns += abs(np.angle(np.exp(1j * dh))) > np.pi / 4
    assert 0.05 < turns / moving < 0.5  # heading change > 45 deg while logged (a 9.1 s window)


def test_log_overlap_share_below_half_percent(scenes):
    hit = total = 0
    for scn in scenes:
        h, n = overlap_share(scn)
        hit, total = hit + h, total + n
    assert hit / total < 0.005, f"{hit} of {total} agents overlap another"


def test_road_edges_keep_the_road_on_their_left(scenes):
    """WOSAC's winding (road on the left of every edge): lane centrelines lie on the road and the
    logged vehicles drive on it. With the left kerbs wound the wrong way 43% of lane points and
    78% of vehicles were off-road; real WOMD scenes: 0% of lane points."""
    lane_off = lane_n = veh_off = veh_n = 0
    for scn in scenes[:12]:
        mp, a, edges = scn.map, scn.agents, scene_road_edges(scn.map)
        lanes = (mp.valid[0] & (mp.kind[0] == MapKind.LANE)).nonzero()[:, 0].tolist()
        pts = torch.cat([mp.points[0, int(mp.start[0, i]):int(mp.start[0, i] + mp.length[0, i])] for i in lanes])
        d = signed_distance_to_road_edges(pts, edges)
        lane_off, lane_n = lane_off + int((d > 0).sum()), lane_n + len(d)
        for i in (a.sim_mask[0] & (a.kind[0] == AgentKind.VEHICLE)).nonzero()[:, 0].tolist():
            v = a.valid[0, i]
            dist = box_distance_to_road_edge(a.xyz[0, i], a.heading[0, i], a.size[0, i], edges, v)
            veh_off, veh_n = veh_off + bool(is_offroad(dist)[v].any()), veh_n + 1
    assert lane_off / lane_n < 0.01, f"{lane_off} of {lane_n} lane points off-road"
    assert veh_off / veh_n < 0.08, f"{veh_off} of {veh_n} logged vehicles leave the road"


def test_overlap_check_detects_a_crash():
    scn = generate_scene(3)
    a = scn.agents
    i, j = int(scn.sdc_index[0]), int(np.flatnonzero(a.valid[0, :, CURRENT_INDEX].numpy())[0])
    a.xyz[0, j, CURRENT_INDEX] = a.xyz[0, i, CURRENT_INDEX] + torch.tensor([0.5, 0.3, 0.0])
    a.valid[0, j, CURRENT_INDEX] = True
    assert overlap_pairs(scn)[i, j, CURRENT_INDEX]


def test_lane_links_connect_lane_ends_to_starts(scenes):
    for scn in scenes[:10]:
        assert lane_link_gaps(scn).max() < 0.5
        m = scn.map
        kinds = set(m.kind[0].tolist())
        assert {MapKind.LANE, MapKind.ROAD_LINE, MapKind.ROAD_EDGE}.issubset(kinds)
        multi = m.length[0][m.point_polyline[0]] > 1
        norm = m.point_dir[0].norm(dim=-1)
        assert torch.allclose(norm[multi], torch.ones_like(norm[multi]), atol=1e-4)
        links = m.links[0]
        assert {LinkKind.SUCCESSOR, LinkKind.LEFT_NEIGHBOR, LinkKind.RIGHT_NEIGHBOR} <= set(
            links[:, 2].tolist()
        ) or (links[:, 2] == LinkKind.SUCCESSOR).any()


def test_signals_have_red_and_green_and_stop_at_lane_start():
    scn = generate_scene(5, control="signal")
    sig, m = scn.signals, scn.map
    assert sig.mask.any() and sig.valid.all()
    states = set(sig.state[0].unique().tolist())
    assert SignalState.STOP in states and SignalState.GO in states
    lanes = sig.lane[0]
    assert (m.kind[0, lanes] == MapKind.LANE).all()
    first = m.points[0, m.start[0, lanes]]
    assert torch.allclose(first, sig.stop_point[0], atol=1e-4)
    assert torch.equal(m.feature_id[0, lanes], sig.lane_id[0])


def test_stop_signs_control_incoming_lanes():
    scn = generate_scene(6, control="all_way_stop")
    m = scn.map
    assert not scn.signals.mask.any()
    signs = torch.nonzero(m.kind[0] == MapKind.STOP_SIGN).flatten()
    assert len(signs) >= 3
    links = m.links[0][m.links[0, :, 2] == LinkKind.STOP_SIGN_CONTROLS]
    assert set(links[:, 0].tolist()) == set(signs.tolist())
    for sign, lane, _ in links.tolist():
        end = m.points[0, m.start[0, lane] + m.length[0, lane] - 1, :2]
        assert (m.points[0, m.start[0, sign], :2] - end).norm() < 15.0


def test_round_trip_through_womd_writer(tmp_path):
    womd = pytest.importorskip("grbo.data.womd")
    scn = generate_scene(8)
    path = tmp_path / "synth.tfrecord"
    womd.write_scenarios(path, [scn])
    back = next(iter(womd.read_scenarios(path)))
    assert back.scenario_id == scn.scenario_id
    assert torch.equal(back.agents.valid, scn.agents.valid)
    assert torch.allclose(back.agents.xyz, scn.agents.xyz, atol=1e-3)
