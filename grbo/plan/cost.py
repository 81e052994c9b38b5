"""Per-step costs of candidate plans and the closed-loop metrics of an executed episode.

``SimStepCost`` feeds the Best-of-N score: per candidate, agent and planned step, whether the
box overlaps another agent's box (``grbo.sim.collision``, real agent sizes) and the
longitudinal acceleration (finite differences of speed, m/s^2, with the last two executed
positions prepended so that the first planned steps have an acceleration too).

``episode_metrics`` turns a ``PlanResult`` into ``SceneMetrics`` (``grbo.metrics.closed_loop``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, STEPS_PER_TOKEN
from grbo.data.scenario import Scenario
from grbo.metrics.closed_loop import (
    SceneMetrics,
    mean_abs_accel,
    plan_consistency,
    progress_ratio,
    speed_accel,
)
from grbo.plan.planner import Candidates, PlanResult
from grbo.sim.collision import any_overlap, boxes_overlap
from grbo.sim.offroad import box_distance_to_road_edge, is_offroad, scene_road_edges


class SimStepCost:
    """Collision [n, A, T] bool and acceleration [n, A, T] of candidates (``StepCost``).

    ``all_agents=False`` (the ego score) checks only the ego against everyone, which costs
    n * T * A exact box tests; ``True`` (the global score) checks every pair with a broad phase.
    """

    def __init__(self, ego: int | None = None, all_agents: bool = False):
        self.ego, self.all_agents = ego, all_agents

    def __call__(self, scn: Scenario, cand: Candidates, prev_xy: Tensor) -> tuple[Tensor, Tensor]:
        n, a, t, _ = cand.traj.shape
        xy = cand.traj[..., :2].transpose(1, 2)  # [n, T, A, 2]
        heading = cand.traj[..., 2].transpose(1, 2)  # [n, T, A]
        size = scn.agents.size[0, :, :2]  # [A, 2]
        valid = cand.valid[:, None, :].expand(n, t, a)
        if self.all_agents:
            hit = any_overlap(xy, heading, size, valid)  # [n, T, A]
        else:
            ego = int(scn.sdc_index[0]) if self.ego is None else self.ego
            hit_e = boxes_overlap(xy[:, :, ego : ego + 1], heading[:, :, ego : ego + 1], size[ego : ego + 1],
                                  xy, heading, size) & valid
            hit_e[:, :, ego] = False
            hit = torch.zeros_like(valid)
            hit[:, :, ego] = hit_e.any(-1)
        full = torch.cat([prev_xy[None].expand(n, -1, -1, -1), cand.traj[..., :2]], 2)  # [n, A, T+2, 2]
        accel = speed_accel(full)[1]  # [n, A, T]
        accel = torch.where(cand.valid[..., None], accel, torch.zeros_like(accel))
        return hit.transpose(1, 2), accel


def executed_collision(res: PlanResult, size: Tensor) -> Tensor:
    """Per-step ego collision of the executed episode over indices 11..90. size [A, 2] -> [80] bool."""
    sl = slice(CURRENT_INDEX + 1, None)
    xy, heading, valid = res.xyz[:, sl, :2], res.heading[:, sl], res.valid[:, sl]
    e = res.ego
    hit = boxes_overlap(xy[e : e + 1], heading[e : e + 1], size[e : e + 1], xy, heading, size[:, None])
    hit &= valid
    hit[e] = False
    return hit.any(0) & valid[e]


def executed_offroad(scn: Scenario, res: PlanResult) -> bool:
    """Whether the ego's box leaves the road (WOSAC signed distance > 0) at any executed step
    11..90; False for a map without road edges."""
    edges = scene_road_edges(scn.map)
    if edges is None:
        return False
    e, sl = res.ego, slice(CURRENT_INDEX + 1, None)
    xyz = res.xyz[e, sl].clone()
    xyz[:, 2] = scn.agents.xyz[0, e, CURRENT_INDEX, 2]
    dist = box_distance_to_road_edge(xyz, res.heading[e, sl], scn.agents.size[0, e], edges, res.valid[e, sl])
    return bool(is_offroad(dist).any())


def episode_metrics(scn: Scenario, res: PlanResult, *, strategy: str, scene_type: str,
                    seed: int) -> SceneMetrics:
    """Closed-loop metrics of one executed episode of B = 1 scene ``scn`` (the log)."""
    e = res.ego
    log = scn.agents
    keep = log.valid[0, e, CURRENT_INDEX:]
    route = log.xy[0, e, CURRENT_INDEX:][keep]
    ego_xy = res.xyz[e, CURRENT_INDEX:, :2]
    prog = float(progress_ratio(ego_xy[-1], route)) if len(route) >= 2 else 1.0
    size = log.size[0, :, :2]
    return SceneMetrics(
        scenario_id=scn.scenario_id[0], scene_type=scene_type, strategy=strategy, seed=seed,
        progress=prog, accel=float(mean_abs_accel(res.xyz[e, CURRENT_INDEX - 1 :, :2])),
        collision=bool(executed_collision(res, size).any()), offroad=executed_offroad(scn, res),
        consistency=float(plan_consistency(res.plans[..., :2], STEPS_PER_TOKEN)),
        replan_s=float(res.replan_s.mean()),
        warm_chosen=_warm_chosen(res))


def _warm_chosen(res: PlanResult) -> float:
    """Share of the replanning steps with a warm start (T_w > 0) whose chosen plan came from the
    Warm-K set; NaN when no step had one."""
    steps = res.t_warm > 0
    return float(res.chosen_warm[steps].float().mean()) if bool(steps.any()) else float("nan")
