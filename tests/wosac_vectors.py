"""Helpers for the WOSAC golden test vectors in ``../shared/testvectors/wosac`` (tests only).

``scenario_from_export`` builds a B = 1 ``Scenario`` from the TF-free scenario export (npz), so
the metric tests do not depend on the TFRecord reader.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from grbo.constants import MapKind
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals

VECTORS = Path(__file__).resolve().parents[2] / "shared" / "testvectors" / "wosac"
SCENE_ID = "637f20cafde22ff8"
CASES = ("waymo_test_submission", "logged", "constant_velocity", "bad")
CONFIGS = {
    "challenge_2025_sim_agents": "2025",
    "challenge_2024": "2024",
    "waymo_unit_test_config": "waymo_unit_test",
}


def require_vectors() -> Path:
    if not (VECTORS / "index.json").exists():
        pytest.skip(f"WOSAC test vectors not found at {VECTORS}")
    return VECTORS


def load_case(case: str) -> tuple[dict, dict, dict]:
    """(rollouts npz dict, official json, features npz dict) of one case."""
    root = require_vectors()
    stem = f"{SCENE_ID}__{case}"
    ro = dict(np.load(root / f"{stem}.npz", allow_pickle=False))
    meta = json.loads((root / f"{stem}.json").read_text())
    feats = dict(np.load(root / f"{stem}__features.npz", allow_pickle=False))
    return ro, meta, feats


def _t(a: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)[None]


def scenario_from_export(path: Path | None = None) -> Scenario:
    d = np.load(path or require_vectors() / f"scenario_{SCENE_ID}.npz", allow_pickle=False)
    ci = int(d["current_time_index"])
    n = d["track_id"].shape[0]
    xyz = np.stack([d["track_x"], d["track_y"], d["track_z"]], -1).astype(np.float32)
    size = np.stack([d["track_length"][:, ci], d["track_width"][:, ci], d["track_height"][:, ci]], -1)
    sdc = np.zeros(n, bool)
    sdc[int(d["sdc_track_index"])] = True
    ttp = np.zeros(n, bool)
    ttp[d["tracks_to_predict"]] = True
    vel = np.stack([d["track_velocity_x"], d["track_velocity_y"]], -1)
    agents = AgentTracks(
        _t(xyz, torch.float32),
        _t(d["track_heading"], torch.float32),
        _t(vel, torch.float32),
        _t(d["track_valid"], torch.bool),
        _t(size, torch.float32),
        _t(d["track_type"] - 1, torch.long),
        _t(d["track_id"], torch.long),
        _t(sdc, torch.bool),
        _t(ttp, torch.bool),
        _t(np.zeros(n, bool), torch.bool),
        _t(np.ones(n, bool), torch.bool),
    )
    # Map: road edges then lanes (the metrics only use these two kinds; order within a kind kept).
    counts = list(d["road_edge_num_points"]) + list(d["lane_num_points"])
    kinds = [MapKind.ROAD_EDGE] * len(d["road_edge_id"]) + [MapKind.LANE] * len(d["lane_id"])
    types = [0] * len(d["road_edge_id"]) + list(d["lane_type"])
    ids = list(d["road_edge_id"]) + list(d["lane_id"])
    pts = np.concatenate([d["road_edge_points"], d["lane_points"]]).astype(np.float32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    p = len(counts)
    mp = MapPolylines(
        _t(pts, torch.float32),
        torch.zeros(1, len(pts), 2),
        _t(np.repeat(np.arange(p), counts), torch.long),
        torch.ones(1, len(pts), dtype=torch.bool),
        _t(np.array(kinds), torch.long),
        _t(np.array(types), torch.long),
        _t(np.array(ids), torch.long),
        _t(starts, torch.long),
        _t(np.array(counts), torch.long),
        torch.zeros(1, p),
        torch.ones(1, p, dtype=torch.bool),
        torch.zeros(1, 0, 3, dtype=torch.long),
        torch.zeros(1, 0, dtype=torch.bool),
    )
    lane_ids = sorted(set(d["signal_lane_id"].tolist()))
    num_l, num_t = len(lane_ids), 91
    state = np.zeros((num_l, num_t), np.int64)
    valid = np.zeros((num_l, num_t), bool)
    stop = np.zeros((num_l, 3), np.float32)
    row = {lid: i for i, lid in enumerate(lane_ids)}
    for step, lid, st, sp in zip(
        d["signal_step"], d["signal_lane_id"], d["signal_state"], d["signal_stop_point"]
    ):
        i = row[int(lid)]
        state[i, step], valid[i, step], stop[i] = st, True, sp
    poly_of = {int(i): k for k, i in enumerate(ids) if kinds[k] == MapKind.LANE}
    lane_poly = np.array([poly_of.get(lid, -1) for lid in lane_ids])
    sig = TrafficSignals(
        _t(lane_poly, torch.long),
        _t(np.array(lane_ids), torch.long),
        _t(state, torch.long),
        _t(valid, torch.bool),
        _t(stop, torch.float32),
        torch.ones(1, num_l, dtype=torch.bool),
    )
    return Scenario((str(d["scenario_id"]),), agents, mp, sig).validate()
