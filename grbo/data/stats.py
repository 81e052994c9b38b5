"""Scene statistics of logged data: ``grbo data stats PATH... [--json]``.

Definitions (all on logged, valid steps; an agent is a real track with at least one valid step):

- ``agents_per_scene``: agents per scene, all and by AgentKind (mean, p50, p90, max);
- ``speed_mps`` / ``accel_mps2``: norm of the logged velocity, and its change over consecutive
  valid steps divided by 0.1 s, per kind (percentiles over all agent-steps);
- ``near_moving_share``: share of agents that at some step are within 10 m (centre distance) of
  another agent moving faster than 1 m/s at that step;
- ``turn_shares``: vehicles whose valid path is longer than 10 m, classified by the wrapped
  heading change between their first and last valid step: straight (|dh| < 30 deg), left
  (dh >= 30 deg, counter-clockwise), right (dh <= -30 deg);
- ``log_collision_share``: share of agents whose box overlaps another valid agent's box at some
  step (separating-axis test, touching boxes do not overlap), also by kind (in real logs mostly
  pedestrians walking in groups);
- ``log_offroad_share_vehicles``: share of vehicles whose box is off the road (WOSAC's signed
  distance to the road edges > 0) at some logged step (real logs: parked cars, driveways);
- ``map_features``: polylines per scene by MapKind (mean) and in total.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from grbo.constants import DT, AgentKind, MapKind
from grbo.data.scenario import Scenario
from grbo.geometry import box_corners, wrap_angle

NEAR_RADIUS_M = 10.0
MOVING_MPS = 1.0
TURN_MIN_PATH_M = 10.0
TURN_THRESHOLD_RAD = math.radians(30.0)
_KINDS = [k.name.lower() for k in AgentKind]
_MAP_KINDS = [k.name.lower() for k in MapKind]


def boxes_overlap(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """Strict separating-axis overlap of convex quadrilaterals. corners [N, 4, 2] -> [N] bool."""
    edges = torch.cat(
        [corners_a.roll(-1, -2) - corners_a, corners_b.roll(-1, -2) - corners_b], -2
    )  # [N, 8, 2]
    axes = torch.stack([-edges[..., 1], edges[..., 0]], -1)[:, [0, 1, 4, 5]]  # 2 normals per box
    pa = torch.einsum("nkd,nad->nka", corners_a, axes)  # [N, 4 corners, 4 axes]
    pb = torch.einsum("nkd,nad->nka", corners_b, axes)
    separated = (pa.amax(1) <= pb.amin(1)) | (pb.amax(1) <= pa.amin(1))
    return ~separated.any(-1)


def _overlapping_agents(xy: Tensor, heading: Tensor, size: Tensor, valid: Tensor) -> Tensor:
    """Agents whose box overlaps another valid box at some step. xy [A, T, 2] (float64),
    heading [A, T], size [A, 3], valid [A, T] -> [A] bool. Broad phase: bounding circles."""
    a = xy.shape[0]
    radius = torch.linalg.vector_norm(size[:, :2], dim=-1) / 2  # [A]
    xy_t = xy.transpose(0, 1)  # [T, A, 2]
    dist = torch.cdist(xy_t, xy_t)  # [T, A, A]
    v = valid.transpose(0, 1)
    upper = torch.ones(a, a, dtype=torch.bool).triu(1)
    cand = (dist < radius[:, None] + radius[None, :]) & v[:, :, None] & v[:, None, :] & upper
    t, i, j = cand.nonzero(as_tuple=True)
    hit = torch.zeros(a, dtype=torch.bool)
    if t.numel() == 0:
        return hit
    origin = xy[i, t]  # boxes relative to the first one, for float precision
    ca = box_corners(xy[i, t] - origin, heading[i, t], size[i, 0], size[i, 1])
    cb = box_corners(xy[j, t] - origin, heading[j, t], size[j, 0], size[j, 1])
    over = boxes_overlap(ca, cb)
    hit[i[over]] = True
    hit[j[over]] = True
    return hit


def _turns(xy: Tensor, heading: Tensor, valid: Tensor, kind: Tensor) -> np.ndarray:
    """Counts [straight, left, right] over moving vehicles of one scene."""
    steps = torch.linalg.vector_norm(xy[:, 1:] - xy[:, :-1], dim=-1) * (valid[:, 1:] & valid[:, :-1])
    moving = (steps.sum(1) > TURN_MIN_PATH_M) & (kind == AgentKind.VEHICLE)
    t = torch.arange(valid.shape[1])
    first = torch.where(valid, t, valid.shape[1]).amin(1).clamp(max=valid.shape[1] - 1)
    last = torch.where(valid, t, -1).amax(1).clamp(min=0)
    rows = torch.arange(len(first))
    dh = wrap_angle(heading[rows, last] - heading[rows, first])[moving]
    left = int((dh >= TURN_THRESHOLD_RAD).sum())
    right = int((dh <= -TURN_THRESHOLD_RAD).sum())
    return np.array([len(dh) - left - right, left, right])


def _scene(scn: Scenario) -> dict:
    ag = scn.agents
    keep = ag.mask[0] & ag.valid[0].any(1)
    valid = ag.valid[0][keep]
    xy = ag.xyz[0][keep][..., :2].double()
    heading = ag.heading[0][keep].double()
    kind = ag.kind[0][keep]
    speed = torch.linalg.vector_norm(ag.velocity[0][keep].double(), dim=-1)  # [A, T]
    pair = valid[:, 1:] & valid[:, :-1]
    accel = (speed[:, 1:] - speed[:, :-1]) / DT
    moving = valid & (speed > MOVING_MPS)
    xy_t = xy.transpose(0, 1)
    close = torch.cdist(xy_t, xy_t) < NEAR_RADIUS_M  # [T, A, A]
    close &= ~torch.eye(len(kind), dtype=torch.bool)
    near = (close & valid.T[:, :, None] & moving.T[:, None, :]).any(2).any(0)
    mk = scn.map.kind[0][scn.map.valid[0]]
    return {
        "agents": np.bincount(kind.numpy(), minlength=len(AgentKind)),
        "speed": [speed[valid & (kind[:, None] == k)].numpy() for k in range(len(AgentKind))],
        "accel": [accel[pair & (kind[:, None] == k)].numpy() for k in range(len(AgentKind))],
        "near": int(near.sum()),
        "turns": _turns(xy, heading, valid, kind),
        "collide": np.bincount(
            kind[_overlapping_agents(xy, heading, ag.size[0][keep].double(), valid)].numpy(),
            minlength=len(AgentKind),
        ),
        "map": np.bincount(mk.numpy(), minlength=len(MapKind)),
        "offroad": _offroad_vehicles(scn, keep),
    }


def _offroad_vehicles(scn: Scenario, keep: Tensor) -> tuple[int, int]:
    """(vehicles whose box is off-road at some valid step by WOSAC's signed distance, vehicles)
    among the kept agents of a B = 1 scene; (0, 0) for a map without road edges."""
    from grbo.sim.offroad import box_distance_to_road_edge, is_offroad, scene_road_edges

    ag = scn.agents
    veh = keep & (ag.kind[0] == AgentKind.VEHICLE)
    edges = scene_road_edges(scn.map)
    if edges is None:
        return 0, 0
    valid = ag.valid[0][veh]  # [V, T]
    size = ag.size[0][veh][:, None].expand(-1, valid.shape[1], -1)
    dist = box_distance_to_road_edge(ag.xyz[0][veh], ag.heading[0][veh], size, edges, valid)
    return int((is_offroad(dist) & valid).any(1).sum()), int(veh.sum())


def _dist(x: np.ndarray, qs: tuple[int, ...]) -> dict:
    if len(x) == 0:
        return {"n": 0}
    out = {"n": int(len(x)), "mean": round(float(x.mean()), 3)}
    out.update({f"p{q}": round(float(v), 3) for q, v in zip(qs, np.percentile(x, qs))})
    return out


def scene_stats(scenes: Iterable[Scenario]) -> dict:
    """Statistics (see the module docstring) over B = 1 scenes (batches are split)."""
    per = [_scene(s.scene(i)) for s in scenes for i in range(s.num_scenes)]
    n = len(per)
    if n == 0:
        return {"num_scenes": 0}
    counts = np.stack([p["agents"] for p in per])  # [S, kinds]
    total_agents = int(counts.sum())
    maps = np.stack([p["map"] for p in per])
    turns = np.sum([p["turns"] for p in per], 0)
    collide = np.sum([p["collide"] for p in per], 0)
    offroad = np.sum([p["offroad"] for p in per], 0)  # [off-road vehicles, vehicles]

    def per_scene(x: np.ndarray) -> dict:
        return {
            "mean": round(float(x.mean()), 2),
            "p50": float(np.median(x)),
            "p90": float(np.percentile(x, 90)),
            "max": int(x.max()),
        }

    return {
        "num_scenes": n,
        "num_agents": total_agents,
        "agents_per_scene": {
            "all": per_scene(counts.sum(1)),
            **{name: per_scene(counts[:, k]) for k, name in enumerate(_KINDS)},
        },
        "speed_mps": {
            name: _dist(np.concatenate([p["speed"][k] for p in per]), (10, 50, 90, 99))
            for k, name in enumerate(_KINDS)
        },
        "accel_mps2": {
            name: _dist(np.concatenate([p["accel"][k] for p in per]), (1, 5, 50, 95, 99))
            for k, name in enumerate(_KINDS)
        },
        "near_moving_share": round(sum(p["near"] for p in per) / max(total_agents, 1), 4),
        "turn_shares": {
            "moving_vehicles": int(turns.sum()),
            **{
                name: round(float(c / max(turns.sum(), 1)), 4)
                for name, c in zip(("straight", "left", "right"), turns)
            },
        },
        "log_collision_share": round(int(collide.sum()) / max(total_agents, 1), 4),
        "log_collision_share_by_kind": {
            name: round(float(collide[k] / max(counts[:, k].sum(), 1)), 4) for k, name in enumerate(_KINDS)
        },
        # vehicles whose box leaves the road (WOSAC signed distance > 0) at some logged step
        "log_offroad_share_vehicles": round(float(offroad[0] / max(offroad[1], 1)), 4),
        "map_features": {
            "per_scene_mean": {name: round(float(maps[:, k].mean()), 2) for k, name in enumerate(_MAP_KINDS)},
            "total": {name: int(maps[:, k].sum()) for k, name in enumerate(_MAP_KINDS)},
        },
    }


def format_stats(stats: dict) -> str:
    """A short human-readable table of ``scene_stats`` output."""
    if not stats.get("num_scenes"):
        return "no scenes"
    lines = [f"scenes: {stats['num_scenes']}   agents: {stats['num_agents']}"]
    aps = stats["agents_per_scene"]
    lines.append("agents per scene (mean / p50 / p90 / max):")
    for name, d in aps.items():
        lines.append(f"  {name:<11} {d['mean']:8.2f} {d['p50']:7.1f} {d['p90']:7.1f} {d['max']:6d}")
    for key, title in (("speed_mps", "speed m/s"), ("accel_mps2", "acceleration m/s^2")):
        lines.append(f"{title}:")
        for name, d in stats[key].items():
            if d.get("n"):
                qs = "  ".join(f"{k}={v:.2f}" for k, v in d.items() if k.startswith("p"))
                lines.append(f"  {name:<11} n={d['n']:<8d} mean={d['mean']:.2f}  {qs}")
    ts = stats["turn_shares"]
    lines.append(f"near a moving agent (<{NEAR_RADIUS_M:g} m): {stats['near_moving_share']:.1%} of agents")
    lines.append(
        f"turns ({ts['moving_vehicles']} moving vehicles): straight {ts['straight']:.1%}, "
        f"left {ts['left']:.1%}, right {ts['right']:.1%}"
    )
    by_kind = ", ".join(f"{k} {v:.2%}" for k, v in stats["log_collision_share_by_kind"].items())
    lines.append(f"log collision share: {stats['log_collision_share']:.2%} of agents ({by_kind})")
    lines.append(f"logged vehicles off the road at some step: {stats['log_offroad_share_vehicles']:.1%}")
    mf = stats["map_features"]
    lines.append(
        "map features per scene (mean): " + ", ".join(f"{k} {v:g}" for k, v in mf["per_scene_mean"].items())
    )
    return "\n".join(lines)
