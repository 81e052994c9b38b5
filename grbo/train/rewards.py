"""Per-agent rewards of post-training rollouts (method.md, section 4, step 3).

The paper's reward is binary and collision-only: ``R^j_i = -1[exists t in [1, T]: Colli^j_i,t]``,
one value per agent ``i`` and rollout ``j``, from the simulator's oriented-box overlap test with
the agents' REAL box sizes (not the canonical token boxes) at every simulated 10 Hz step
(indices 11 .. 90). Two optional terms address the limitation the paper names (the safety-only
reward lowers realism slightly):

- off-road: ``-1[a vehicle's box leaves the drivable area at any step]`` (WOSAC's off-road test
  through ``grbo.sim.offroad``), only for vehicles that start on the road;
- realism: ``-kinematic_penalty`` in [0, 1], the mean over steps of how far the agent's speed
  changes and turns exceed type-specific physical limits (longitudinal acceleration, yaw rate,
  lateral acceleration). It is a per-agent kinematic *plausibility* penalty, not a likelihood:
  human logs almost never exceed the limits, so it is ~0 on realistic motion and grows with jerky
  or physically impossible motion, which is what the WOSAC kinematic likelihoods punish.

Shapes: ``R`` rollouts (B*G rows), ``A`` agents, ``T`` = 80 simulated steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import DT, AgentKind
from grbo.geometry import wrap_angle
from grbo.train.posttrain_config import RewardConfig


@dataclass(frozen=True)
class RewardTerms:
    """Per-agent reward and its parts. All [R, A]; agents outside ``mask`` hold 0."""

    reward: Tensor  # float32, the weighted sum (what advantages are computed from)
    collided: Tensor  # bool, overlapped another simulated agent at some step
    offroad: Tensor  # bool, left the road at some step (all False when the term is off)
    kinematic: Tensor  # float32 in [0, 1], kinematic penalty (0 when the term is off)
    mask: Tensor  # bool, simulated agents that receive a reward


def kinematic_penalty(traj: Tensor, valid: Tensor, kind: Tensor, cfg: RewardConfig) -> Tensor:
    """Mean over steps of min(1, sum of relative excesses over the kinematic limits).

    traj [R, A, T, 3] (x, y in metres, heading in radians at 10 Hz), valid [R, A, T] bool,
    kind [R, A] AgentKind -> penalty [R, A] in [0, 1] (0 for agents with fewer than 3 valid steps).
    Excess of a quantity q over its limit L is relu(|q| - L) / L.
    """
    xy, heading = traj[..., :2], traj[..., 2]
    vel = (xy[..., 1:, :] - xy[..., :-1, :]) / DT  # [R, A, T-1, 2]
    speed = torch.linalg.vector_norm(vel, dim=-1)
    yaw_rate = wrap_angle(heading[..., 1:] - heading[..., :-1]) / DT
    accel = (speed[..., 1:] - speed[..., :-1]) / DT  # [R, A, T-2]
    ok1 = valid[..., 1:] & valid[..., :-1]
    ok2 = ok1[..., 1:] & ok1[..., :-1]
    row = kind.clamp(max=int(AgentKind.CYCLIST))  # OTHER uses the vehicle limits
    row = torch.where(kind == int(AgentKind.OTHER), torch.zeros_like(row), row)

    def limit(values: tuple[float, float, float]) -> Tensor:
        return torch.tensor(values, dtype=traj.dtype, device=traj.device)[row].unsqueeze(-1)  # [R, A, 1]

    def excess(q: Tensor, lim: Tensor) -> Tensor:
        return torch.relu(q.abs() - lim) / lim

    lat = speed[..., 1:] * yaw_rate[..., 1:]
    per_step = (excess(accel, limit(cfg.accel_limit)) + excess(yaw_rate[..., 1:], limit(cfg.yaw_rate_limit))
                + excess(lat, limit(cfg.lat_accel_limit))).clamp(max=1.0)
    per_step = torch.where(ok2, per_step, torch.zeros_like(per_step))
    return per_step.sum(-1) / ok2.sum(-1).clamp(min=1)


def collided_any_step(traj: Tensor, valid: Tensor, size: Tensor) -> Tensor:
    """Whether each agent's real-size box overlaps any other valid agent at some step.

    traj [R, A, T, 3], valid [R, A, T] bool, size [R, A, 2 or 3] (length, width, ...) -> [R, A] bool.
    Uses the simulator's oriented-box test (``grbo.sim.collision``) per step.
    """
    from grbo.sim.collision import any_overlap

    xy = traj[..., :2].transpose(1, 2)  # [R, T, A, 2]: the simulator works per step
    heading = traj[..., 2].transpose(1, 2)
    hit = any_overlap(xy, heading, size[:, None, :, :2], valid.transpose(1, 2))  # [R, T, A]
    return (hit.transpose(1, 2) & valid).any(-1)


def offroad_any_step(traj: Tensor, valid: Tensor, scn, group_size: int) -> Tensor:
    """Vehicles whose real-size box leaves the road at some step, among those on it at the first.

    traj [R, A, T, 3], valid [R, A, T]; scn the R-row Scenario (rows b*G .. b*G+G-1 share scene
    b's map, G = ``group_size``) -> [R, A] bool. Uses WOSAC's signed corner distance to the road
    edges (``grbo.sim.offroad``); z is the logged z at the current step, held constant. A scene
    without road edges has no off-road agents.
    """
    from grbo.constants import CURRENT_INDEX
    from grbo.sim.offroad import box_distance_to_road_edge, is_offroad, scene_road_edges

    agents, mp = scn.agents, scn.map
    z = agents.xyz[:, :, CURRENT_INDEX, 2:3].unsqueeze(2).expand(*traj.shape[:3], 1)
    xyz = torch.cat([traj[..., :2], z], -1)
    size = agents.size.unsqueeze(2).expand(*traj.shape[:3], 3)
    off = torch.zeros(valid.shape, dtype=torch.bool, device=traj.device)
    for b in range(traj.shape[0] // group_size):  # one road-edge index per scene, not per rollout
        r0 = b * group_size
        edges = scene_road_edges(mp, r0)
        if edges is None:
            continue
        rows = slice(r0, r0 + group_size)
        dist = box_distance_to_road_edge(xyz[rows], traj[rows, ..., 2], size[rows], edges.to(traj.device),
                                         valid[rows])
        off[rows] = is_offroad(dist)
    started_on = ~off[..., 0]
    is_vehicle = agents.kind == int(AgentKind.VEHICLE)
    return (off & valid).any(-1) & started_on & is_vehicle


def compute_rewards(traj: Tensor, valid: Tensor, scn, cfg: RewardConfig, group_size: int = 1) -> RewardTerms:
    """All reward terms of R rollouts. traj [R, A, T, 3] simulated poses at steps 11 .. 90,
    valid [R, A, T] bool, scn the R-row Scenario the rollouts came from (sizes, kinds, map; rows
    b*G .. b*G+G-1 are scene b with G = ``group_size``)."""
    agents = scn.agents
    mask = agents.sim_mask & valid.any(-1)
    size = agents.size
    collided = collided_any_step(traj, valid, size) & mask
    reward = -cfg.collision * collided.to(traj.dtype)
    offroad = torch.zeros_like(collided)
    if cfg.offroad > 0:
        offroad = offroad_any_step(traj, valid, scn, group_size) & mask
        reward = reward - cfg.offroad * offroad.to(traj.dtype)
    kin = torch.zeros_like(reward)
    if cfg.realism > 0:
        kin = kinematic_penalty(traj, valid, agents.kind, cfg) * mask
        reward = reward - cfg.realism * kin
    reward = torch.where(mask, reward, torch.zeros_like(reward))
    return RewardTerms(reward=reward, collided=collided, offroad=offroad, kinematic=kin, mask=mask)
