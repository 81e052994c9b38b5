"""Turn simulated traffic into a WOMD-like log: the ``Scenario`` datatype (B = 1).

Recording follows WOMD: 91 steps at 10 Hz, current step 10; an agent is valid while it exists and
is within the perception radius of the SDC (so agents enter and leave); the SDC is a moving
vehicle seen at all 91 steps; up to 8 ``tracks_to_predict`` are picked among agents near the SDC
that are seen at the current step and most of the future, preferring moving, turning and
vulnerable ones. Velocities are central differences of the logged positions. The local junction
frame is rotated and shifted to arbitrary scene coordinates (hundreds of metres to kilometres).
"""

from __future__ import annotations

import numpy as np
import torch

from grbo.constants import CURRENT_INDEX, DT, NUM_STEPS, AgentKind, MapKind
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals
from grbo.data.synth.roads import Network
from grbo.data.synth.routes import LEFT, RIGHT, Routes
from grbo.data.synth.traffic import Pool, Tracks


def choose_sdc(tr: Tracks, pool: Pool, rng: np.random.Generator) -> int | None:
    """Index of a vehicle seen at all steps, moving at some point, near the junction; None if none."""
    full = tr.active.all(1) & (pool.route >= 0) & (pool.kind == AgentKind.VEHICLE)
    travel = np.linalg.norm(tr.xy[:, -1] - tr.xy[:, 0], axis=1)
    cand = np.flatnonzero(full & (travel > 8.0))
    if len(cand) == 0:
        return None
    dist = np.linalg.norm(tr.xy[cand, CURRENT_INDEX], axis=1)
    score = -dist + rng.normal(0, 12.0, len(cand))
    return int(cand[score.argmax()])


def _velocity(xy: np.ndarray, valid: np.ndarray, speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Central differences where both neighbours are valid, one-sided otherwise. [A, T, 2]."""
    fwd = np.zeros_like(xy)
    fwd[:, :-1] = (xy[:, 1:] - xy[:, :-1]) / DT
    ok_f = np.zeros_like(valid)
    ok_f[:, :-1] = valid[:, 1:] & valid[:, :-1]
    bwd = np.zeros_like(xy)
    bwd[:, 1:] = fwd[:, :-1]
    ok_b = np.zeros_like(valid)
    ok_b[:, 1:] = ok_f[:, :-1]
    both = (ok_f & ok_b)[..., None]
    vel = np.where(both, (fwd + bwd) / 2, np.where(ok_f[..., None], fwd, bwd))
    lone = valid & ~ok_f & ~ok_b
    lone_v = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    vel = np.where(lone[..., None], lone_v, vel)
    return np.where(valid[..., None], vel, 0.0)


def _to_predict(
    valid: np.ndarray,
    xy: np.ndarray,
    kind: np.ndarray,
    turning: np.ndarray,
    moving: np.ndarray,
    sdc: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Up to 8 interesting agents (bool [A]) near the SDC, as WOMD's tracks_to_predict."""
    ok = valid[:, CURRENT_INDEX] & (valid[:, CURRENT_INDEX:].mean(1) > 0.8)
    ok[sdc] = False
    dist = np.linalg.norm(xy[:, CURRENT_INDEX] - xy[sdc, CURRENT_INDEX], axis=1)
    ok &= dist < 45.0
    score = (
        -dist + 15.0 * moving + 10.0 * turning + 8.0 * (kind != AgentKind.VEHICLE) + rng.normal(0, 4, len(ok))
    )
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-score[idx])][: int(rng.integers(2, 9))]
    out = np.zeros(len(ok), bool)
    out[idx] = True
    return out


def _of_interest(valid: np.ndarray, xy: np.ndarray, pick: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The closest-approaching pair among ``pick`` agents (half the scenes; WOMD objects_of_interest)."""
    out = np.zeros(len(pick), bool)
    idx = np.flatnonzero(pick)
    if len(idx) < 2 or rng.random() < 0.5:
        return out
    d = np.linalg.norm(xy[idx, None] - xy[None, idx], axis=-1)
    both = valid[idx, None] & valid[None, idx]
    d = np.where(both, d, np.inf).min(-1)
    np.fill_diagonal(d, np.inf)
    i, j = np.unravel_index(d.argmin(), d.shape)
    if np.isfinite(d[i, j]) and d[i, j] < 10.0:
        out[idx[[i, j]]] = True
    return out


def record(
    net: Network,
    routes: Routes,
    pool: Pool,
    tr: Tracks,
    conn_state: np.ndarray,
    sdc: int,
    scenario_id: str,
    rng: np.random.Generator,
) -> Scenario:
    """Build the B = 1 Scenario. conn_state [C, NUM_STEPS] are connector signal states per step."""
    radius = rng.uniform(65.0, 95.0)
    near = np.linalg.norm(tr.xy - tr.xy[sdc][None], axis=-1) < radius
    valid = tr.active & near
    keep = np.flatnonzero(valid.any(1))
    keep = np.concatenate([rng.permutation(keep[keep != sdc]), [sdc]])  # WOMD often lists the SDC last
    valid, xy_local, head_local = valid[keep], tr.xy[keep], tr.heading[keep]
    # Scene frame: arbitrary rotation and offset, gentle ground slope.
    rot = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(-2500.0, 2500.0, 2)
    z0, grad = rng.uniform(-20.0, 60.0), rng.normal(0, 0.01, 2)
    to_scene = lambda p: origin + p @ np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])  # noqa: E731
    xy = to_scene(xy_local)
    ground = lambda p: z0 + p @ grad  # noqa: E731
    size = pool.size[keep]
    z = ground(xy_local) + size[:, None, 2] / 2
    heading = head_local + rot
    vel = _velocity(xy, valid, tr.speed[keep], heading)
    xyz = np.where(valid[..., None], np.concatenate([xy, z[..., None]], -1), 0.0)
    heading = np.where(valid, heading, 0.0)
    kind = pool.kind[keep]
    r = np.maximum(pool.route[keep], 0)
    turning = (pool.route[keep] >= 0) & np.isin(routes.movement[r], [LEFT, RIGHT])
    moving = (tr.speed[keep] > 0.5).any(1)
    pred = _to_predict(valid, xy, kind, turning, moving, len(keep) - 1, rng)
    interest = _of_interest(valid, xy, pred, rng)
    ids = rng.choice(np.arange(1, 4000), size=len(keep), replace=False)
    a = len(keep)
    agents = AgentTracks(
        xyz=_t(xyz, torch.float32),
        heading=_t(heading, torch.float32),
        velocity=_t(vel, torch.float32),
        valid=_t(valid, torch.bool),
        size=_t(size, torch.float32),
        kind=_t(kind, torch.int64),
        object_id=_t(ids, torch.int64),
        is_sdc=_t(np.arange(a) == a - 1, torch.bool),
        to_predict=_t(pred, torch.bool),
        of_interest=_t(interest, torch.bool),
        mask=_t(np.ones(a, bool), torch.bool),
    )
    mp, fid = _map(net, to_scene, ground, rng)
    sig = _signals(net, conn_state, mp, fid, to_scene, ground)
    return Scenario(
        (scenario_id,),
        agents,
        mp,
        sig,
        {"source": "grbo.synth", "control": net.control, "num_arms": len(net.arms)},
    )


def _t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x)).to(dtype).unsqueeze(0)


def _map(net: Network, to_scene, ground, rng: np.random.Generator) -> tuple[MapPolylines, np.ndarray]:
    feats = net.features
    lens = np.array([len(f.pts) for f in feats])
    start = np.concatenate([[0], np.cumsum(lens)[:-1]])
    local = np.concatenate([f.pts for f in feats])
    pts = np.concatenate([to_scene(local), ground(local)[:, None]], 1)
    owner = np.repeat(np.arange(len(feats)), lens)
    d = np.zeros((len(pts), 2))
    d[:-1] = pts[1:, :2] - pts[:-1, :2]
    last = start + lens - 1
    d[last] = np.where((lens > 1)[:, None], d[np.maximum(last - 1, 0)], 0.0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    d[last[lens == 1]] = 0.0
    fid = int(rng.integers(100, 900)) + np.arange(len(feats))
    links = np.array(net.links, dtype=np.int64).reshape(-1, 3)
    mp = MapPolylines(
        points=_t(pts, torch.float32),
        point_dir=_t(d, torch.float32),
        point_polyline=_t(owner, torch.int64),
        point_valid=_t(np.ones(len(pts), bool), torch.bool),
        kind=_t([f.kind for f in feats], torch.int64),
        type=_t([f.type for f in feats], torch.int64),
        feature_id=_t(fid, torch.int64),
        start=_t(start, torch.int64),
        length=_t(lens, torch.int64),
        speed_limit=_t([f.speed_limit for f in feats], torch.float32),
        valid=_t(np.ones(len(feats), bool), torch.bool),
        links=_t(links, torch.int64),
        link_valid=_t(np.ones(len(links), bool), torch.bool),
    )
    return mp, fid


def _signals(
    net: Network, conn_state: np.ndarray, mp: MapPolylines, fid: np.ndarray, to_scene, ground
) -> TrafficSignals:
    if net.control != "signal":
        z = np.zeros((0,))
        return TrafficSignals(
            lane=_t(z, torch.int64),
            lane_id=_t(z, torch.int64),
            state=_t(np.zeros((0, NUM_STEPS)), torch.int64),
            valid=_t(np.zeros((0, NUM_STEPS), bool), torch.bool),
            stop_point=_t(np.zeros((0, 3)), torch.float32),
            mask=_t(z, torch.bool),
        )
    lanes = np.array([c.feature for c in net.connectors])
    first = np.stack([net.features[f].pts[0] for f in lanes])
    stop = np.concatenate([to_scene(first), ground(first)[:, None]], 1)
    assert all(net.features[f].kind == MapKind.LANE for f in lanes)
    return TrafficSignals(
        lane=_t(lanes, torch.int64),
        lane_id=_t(fid[lanes], torch.int64),
        state=_t(conn_state, torch.int64),
        valid=_t(np.ones(conn_state.shape, bool), torch.bool),
        stop_point=_t(stop, torch.float32),
        mask=_t(np.ones(len(lanes), bool), torch.bool),
    )
