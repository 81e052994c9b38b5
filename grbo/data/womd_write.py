"""``Scenario`` datatype -> WOMD ``Scenario`` proto (raw view, wire-identical to the typed one).

Object states and map points are serialized in bulk with numpy (``grbo.data.wire``). Inverse of
the reader in ``grbo.data.womd``: reading what this writes gives back an equal ``Scenario``
(every valid state carries the agent's one box size; an invalid state is ``valid: false`` only;
lane entry lanes are derived from the successor links; timestamps are ``i / 10`` s unless
``extras["timestamps"]`` holds the scene's own).
"""

from __future__ import annotations

import numpy as np

from grbo.constants import CURRENT_INDEX, NUM_STEPS, LinkKind, MapKind
from grbo.data import womd_proto as P
from grbo.data.scenario import Scenario
from grbo.data.wire import encode_fixed
from grbo.errors import DataError

MPH_TO_MPS = 0.44704
_STATE_FIELDS = [
    (2, "d"),
    (3, "d"),
    (4, "d"),
    (5, "f"),
    (6, "f"),
    (7, "f"),
    (8, "f"),
    (9, "f"),
    (10, "f"),
    (11, "b"),
]
_POINT_FIELDS = [(1, "d"), (2, "d"), (3, "d")]
_INVALID_STATE = b"\x58\x00"  # valid: false
_SUB = {
    MapKind.LANE: "lane",
    MapKind.ROAD_LINE: "road_line",
    MapKind.ROAD_EDGE: "road_edge",
    MapKind.CROSSWALK: "crosswalk",
    MapKind.SPEED_BUMP: "speed_bump",
    MapKind.DRIVEWAY: "driveway",
    MapKind.STOP_SIGN: "stop_sign",
}


def scene_to_raw(scn: Scenario) -> P.RawScenario:
    """One scene (B = 1, unpadded) -> ``womd_proto.RawScenario``."""
    if scn.num_scenes != 1:
        raise DataError(f"scene_to_raw: expected one scene, got a batch of {scn.num_scenes}")
    raw = P.RawScenario()
    raw.scenario_id = scn.scenario_id[0]
    stamps = scn.extras.get("timestamps")
    if stamps is None or len(stamps) != NUM_STEPS:
        stamps = [i / 10 for i in range(NUM_STEPS)]
    raw.timestamps_seconds.extend(stamps)
    raw.current_time_index = CURRENT_INDEX
    _write_tracks(raw, scn)
    _write_map(raw, scn)
    _write_signals(raw, scn)
    return raw


def _write_tracks(raw, scn: Scenario) -> None:
    ag = scn.agents
    valid = ag.valid[0].numpy()
    a, t = valid.shape
    cols = np.zeros((a, t, 10), dtype=np.float64)
    cols[..., 0:3] = ag.xyz[0].numpy()
    cols[..., 3:6] = ag.size[0].numpy()[:, None, :]
    cols[..., 6] = ag.heading[0].numpy()
    cols[..., 7:9] = ag.velocity[0].numpy()
    cols[..., 9] = 1.0
    encoded = iter(encode_fixed(cols[valid], _STATE_FIELDS))
    states = [next(encoded) if v else _INVALID_STATE for v in valid.reshape(-1).tolist()]
    kinds = ag.kind[0].tolist()
    ids = ag.object_id[0].tolist()
    for i in range(a):
        tr = raw.tracks.add()
        tr.id = ids[i]
        tr.object_type = kinds[i] + 1
        tr.states.extend(states[i * t : (i + 1) * t])
    sdc = np.flatnonzero(ag.is_sdc[0].numpy())
    if len(sdc):
        raw.sdc_track_index = int(sdc[0])
    difficulty = scn.extras.get("tracks_to_predict_difficulty", {})
    for i in np.flatnonzero(ag.to_predict[0].numpy()).tolist():
        req = raw.tracks_to_predict.add()
        req.track_index = i
        if difficulty.get(i):
            req.difficulty = difficulty[i]
    raw.objects_of_interest.extend([ids[i] for i in np.flatnonzero(ag.of_interest[0].numpy()).tolist()])


def _write_map(raw, scn: Scenario) -> None:
    mp = scn.map
    kinds, types, fids = mp.kind[0].tolist(), mp.type[0].tolist(), mp.feature_id[0].tolist()
    starts, lengths, speeds = mp.start[0].tolist(), mp.length[0].tolist(), mp.speed_limit[0].tolist()
    pts = mp.points[0].numpy().astype(np.float64)
    point_bytes = encode_fixed(pts, _POINT_FIELDS)
    out: dict[int, dict[int, list[int]]] = {k: {} for k in LinkKind}  # kind -> from -> [to ids]
    entry: dict[int, list[int]] = {}
    for src, dst, kind in mp.links[0][mp.link_valid[0]].tolist():
        out[kind].setdefault(src, []).append(fids[dst])
        if kind == LinkKind.SUCCESSOR:
            entry.setdefault(dst, []).append(fids[src])
    for p, kind in enumerate(kinds):
        feat = raw.map_features.add()
        feat.id = fids[p]
        sub = getattr(feat, _SUB[MapKind(kind)])
        s, n = starts[p], lengths[p]
        if kind == MapKind.STOP_SIGN:
            sub.SetInParent()
            if n:
                sub.position.x, sub.position.y, sub.position.z = pts[s].tolist()
            sub.lane.extend(out[LinkKind.STOP_SIGN_CONTROLS].get(p, []))
            continue
        if kind in (MapKind.CROSSWALK, MapKind.SPEED_BUMP, MapKind.DRIVEWAY):
            sub.polygon.extend(point_bytes[s : s + n])
            if not n:
                sub.SetInParent()
            continue
        sub.polyline.extend(point_bytes[s : s + n])
        if types[p]:
            sub.type = types[p]
        if not n and not types[p]:
            sub.SetInParent()
        if kind == MapKind.LANE:
            if speeds[p] > 0:
                sub.speed_limit_mph = speeds[p] / MPH_TO_MPS
            sub.entry_lanes.extend(entry.get(p, []))
            sub.exit_lanes.extend(out[LinkKind.SUCCESSOR].get(p, []))
            for fid in out[LinkKind.LEFT_NEIGHBOR].get(p, []):
                sub.left_neighbors.add().feature_id = fid
            for fid in out[LinkKind.RIGHT_NEIGHBOR].get(p, []):
                sub.right_neighbors.add().feature_id = fid


def _write_signals(raw, scn: Scenario) -> None:
    sig = scn.signals
    lane_ids = sig.lane_id[0].tolist()
    state = sig.state[0].numpy()
    valid = sig.valid[0].numpy() & sig.mask[0].numpy()[:, None]
    stop = sig.stop_point[0].numpy().astype(np.float64)
    has_stop = (stop != 0).any(1)
    for step in range(NUM_STEPS):
        dms = raw.dynamic_map_states.add()
        for row in np.flatnonzero(valid[:, step]).tolist():
            ls = dms.lane_states.add()
            ls.lane = lane_ids[row]
            ls.state = int(state[row, step])
            if has_stop[row]:
                ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = stop[row].tolist()
