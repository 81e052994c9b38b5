"""Closed-loop planning metrics (method.md, section 5): progress, acceleration, collision,
off-road and plan-to-plan consistency, per scene, and their mean / std over scenes and seeds.

- **Progress**: terminal progress ratio towards the goal along the route. The route is the
  SDC's logged path from the current step (index 10) to its last valid step (the goal); the
  executed final position is projected onto it; ratio = arc length at the projection / route
  length, in [0, 1] (log replay scores 1).
- **Acceleration**: mean absolute longitudinal acceleration (finite differences of speed,
  m/s^2) of the executed SDC trajectory over indices 10..90.
- **Collision** / **off-road**: the SDC overlaps another agent / leaves the road at any
  executed step in 11..90 (computed by the planner with ``grbo.sim``; booleans here).
- **Consistency**: mean displacement (m) between consecutive chosen plans over their overlap.
  Plan r covers the 80 steps after replanning step r; plan r+1 starts ``shift`` steps later, so
  the overlap is plan_r[shift:] vs plan_{r+1}[:-shift].
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from grbo.constants import DT, STEPS_PER_TOKEN


def route_arclength(xy: Tensor, route: Tensor, route_valid: Tensor | None = None) -> Tensor:
    """Arc length along a polyline route at the projection of each point.

    xy [..., N, 2] points, route [..., R, 2] (R >= 2), route_valid [..., R] (a valid prefix
    padded with invalid points) -> [..., N] metres in [0, route length].
    """
    if route_valid is None:
        route_valid = torch.ones(route.shape[:-1], dtype=torch.bool, device=route.device)
    a, b = route[..., :-1, :], route[..., 1:, :]  # [..., R-1, 2]
    seg_ok = route_valid[..., :-1] & route_valid[..., 1:]
    seg = b - a
    seg_len = torch.linalg.norm(seg, dim=-1) * seg_ok  # [..., R-1]
    s0 = torch.cumsum(seg_len, -1) - seg_len  # arc length at segment start
    rel = xy[..., :, None, :] - a[..., None, :, :]  # [..., N, R-1, 2]
    t = (rel * seg[..., None, :, :]).sum(-1) / (seg_len**2).clamp_min(1e-12)[..., None, :]
    t = t.clamp(0, 1)
    foot = a[..., None, :, :] + t[..., None] * seg[..., None, :, :]
    dist = torch.linalg.norm(xy[..., :, None, :] - foot, dim=-1)
    usable = seg_ok[..., None, :] & (seg_len[..., None, :] > 0)
    dist = torch.where(usable, dist, torch.full_like(dist, math.inf))
    j = dist.argmin(-1, keepdim=True)  # [..., N, 1]
    s = torch.gather(s0[..., None, :].expand_as(dist), -1, j) + torch.gather(t, -1, j) * torch.gather(
        seg_len[..., None, :].expand_as(dist), -1, j)
    return s[..., 0]


def progress_ratio(final_xy: Tensor, route: Tensor, route_valid: Tensor | None = None) -> Tensor:
    """Terminal progress ratio. final_xy [..., 2], route [..., R, 2] -> [...] in [0, 1]."""
    if route_valid is None:
        route_valid = torch.ones(route.shape[:-1], dtype=torch.bool, device=route.device)
    ok = route_valid[..., :-1] & route_valid[..., 1:]
    total = (torch.linalg.norm(torch.diff(route, dim=-2), dim=-1) * ok).sum(-1)
    s = route_arclength(final_xy[..., None, :], route, route_valid)[..., 0]
    return torch.where(total > 0, s / total.clamp_min(1e-9), torch.ones_like(s))


def speed_accel(xy: Tensor, dt: float = DT) -> tuple[Tensor, Tensor]:
    """Speed and longitudinal acceleration by finite differences.

    xy [..., T, 2] -> speed [..., T-1] (m/s, between steps), accel [..., T-2] (m/s^2).
    """
    speed = torch.linalg.norm(torch.diff(xy, dim=-2), dim=-1) / dt
    return speed, torch.diff(speed, dim=-1) / dt


def mean_abs_accel(xy: Tensor, dt: float = DT) -> Tensor:
    """Mean |acceleration| of a trajectory. xy [..., T, 2] -> [...] m/s^2."""
    return speed_accel(xy, dt)[1].abs().mean(-1)


def plan_consistency(plans: Tensor, shift: int = STEPS_PER_TOKEN, valid: Tensor | None = None) -> Tensor:
    """Mean displacement between consecutive plans over their overlap.

    plans [..., R, H, 2]: the plan chosen at each of R replanning steps (H steps each, scene
    frame), step r + 1 starting ``shift`` steps after step r; valid [..., R] marks plans that
    exist. -> [...] metres (NaN when fewer than two consecutive valid plans).
    """
    if valid is None:
        valid = torch.ones(plans.shape[:-2], dtype=torch.bool, device=plans.device)
    gap = plans[..., :-1, shift:, :] - plans[..., 1:, :-shift, :]
    d = torch.linalg.norm(gap, dim=-1).mean(-1)  # [..., R-1]
    ok = (valid[..., :-1] & valid[..., 1:]).to(d.dtype)
    return (d * ok).sum(-1) / ok.sum(-1)


@dataclass(frozen=True)
class SceneMetrics:
    """Closed-loop metrics of one scene and seed (units in the module docstring)."""

    scenario_id: str
    scene_type: str
    strategy: str
    seed: int
    progress: float
    accel: float
    collision: bool
    offroad: bool
    consistency: float
    replan_s: float  # mean wall time per replanning step, seconds
    warm_chosen: float = math.nan  # share of replanning steps whose chosen plan was a Warm-K rollout

    def as_dict(self) -> dict:
        return asdict(self)


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    x = torch.tensor([v for v in values if not math.isnan(v)], dtype=torch.float64)
    if len(x) == 0:
        return math.nan, math.nan
    return float(x.mean()), float(x.std(unbiased=False)) if len(x) > 1 else 0.0


def aggregate(rows: Iterable[SceneMetrics]) -> list[dict]:
    """Group per-scene rows by (strategy, scene_type) and average over scenes and seeds.

    Returns rows ``{strategy, scene_type, progress_mean, progress_std, accel_mean, accel_std,
    collision_rate, offroad_rate, consistency_mean, consistency_std, replan_s, warm_chosen_share,
    scenes, seeds, n}`` (``warm_chosen_share``: how often the chosen plan was a Warm-K rollout; 0 for Top-K).
    """
    groups: dict[tuple[str, str], list[SceneMetrics]] = {}
    for r in rows:
        groups.setdefault((r.strategy, r.scene_type), []).append(r)
    out = []
    for (strategy, scene_type), rs in groups.items():
        pm, ps = _mean_std([r.progress for r in rs])
        am, as_ = _mean_std([r.accel for r in rs])
        cm, cs = _mean_std([r.consistency for r in rs])
        out.append({
            "strategy": strategy, "scene_type": scene_type,
            "progress_mean": pm, "progress_std": ps, "accel_mean": am, "accel_std": as_,
            "collision_rate": _mean_std([float(r.collision) for r in rs])[0],
            "offroad_rate": _mean_std([float(r.offroad) for r in rs])[0],
            "consistency_mean": cm, "consistency_std": cs,
            "replan_s": _mean_std([r.replan_s for r in rs])[0],
            "warm_chosen_share": _mean_std([r.warm_chosen for r in rs])[0],
            "scenes": len({r.scenario_id for r in rs}), "seeds": len({r.seed for r in rs}), "n": len(rs),
        })
    return out


def paired_differences(rows: Iterable[SceneMetrics], baseline: str = "topk") -> list[dict]:
    """Each strategy against ``baseline`` on the same (scene, seed) episodes, per scene type.

    Scenes differ far more than strategies do (progress spans 0-100% across scenes), so the
    per-episode difference is the sharper comparison. Returns rows ``{strategy, scene_type, n,
    d_progress_mean, d_progress_se, d_accel_mean, d_accel_se, d_collision_mean, progress_wins}``:
    mean and standard error (std / sqrt(n)) of strategy minus baseline over the n matched
    episodes, and the share of episodes where the strategy made more progress (ties count half).
    """
    rows = list(rows)
    base = {(r.scene_type, r.scenario_id, r.seed): r for r in rows if r.strategy == baseline}
    groups: dict[tuple[str, str], list[tuple[SceneMetrics, SceneMetrics]]] = {}
    for r in rows:
        b = base.get((r.scene_type, r.scenario_id, r.seed))
        if r.strategy != baseline and b is not None:
            groups.setdefault((r.strategy, r.scene_type), []).append((r, b))
    out = []
    for (strategy, scene_type), pairs in groups.items():
        dp, dp_se = _mean_se([r.progress - b.progress for r, b in pairs])
        da, da_se = _mean_se([r.accel - b.accel for r, b in pairs])
        dc, _ = _mean_se([float(r.collision) - float(b.collision) for r, b in pairs])
        wins = sum(1.0 if r.progress > b.progress else 0.5 if r.progress == b.progress else 0.0 for r, b in pairs)
        out.append({"strategy": strategy, "scene_type": scene_type, "baseline": baseline, "n": len(pairs),
                    "d_progress_mean": dp, "d_progress_se": dp_se, "d_accel_mean": da, "d_accel_se": da_se,
                    "d_collision_mean": dc, "progress_wins": wins / len(pairs)})
    return out


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n); NaN for n < 2)."""
    d = torch.tensor(values, dtype=torch.float64)
    se = float(d.std(unbiased=True) / math.sqrt(len(d))) if len(d) > 1 else math.nan
    return float(d.mean()), se
