"""WOSAC per-object features, batched over rollouts, objects and steps.

Follows the official ``metric_features`` (waymo-open-dataset, sim-agents challenge 2025):

- sim agents are the tracks valid at the current step (index 10), evaluated objects the SDC plus
  ``tracks_to_predict`` among them, ids sorted ascending; every sim agent is an "other" object;
- a rollout is the logged history (steps 0..10) followed by the 80 simulated steps; box sizes in
  the future are those of step 10; the log is scored the same way with its own future;
- features are computed on the 91-step trajectories in float32 scene coordinates and sliced to
  the 80 future steps.

Shapes: R rollouts (1 for the log), N sim agents, E evaluated objects, T = 80 future steps.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, DT, NUM_FUTURE_STEPS
from grbo.data.scenario import Scenario
from grbo.errors import DataError
from grbo.metrics.interaction import distance_to_nearest_object, time_to_collision
from grbo.sim.kinematics import kinematic_features
from grbo.sim.offroad import RoadEdges, box_distance_to_road_edge, scene_road_edges
from grbo.sim.signals import TrafficLightMap, red_light_violations, traffic_light_map_from_scenario

H = CURRENT_INDEX + 1  # history steps, current included


@dataclass(frozen=True)
class WosacContext:
    """Static per-scene inputs: the logged tracks of the N sim agents and the map."""

    scenario_id: str
    sim_ids: Tensor  # [N] int64, scenario track order
    eval_pos: Tensor  # [E] int64, positions in sim_ids, ids ascending
    object_type: Tensor  # [E] int64, WOMD object type (1 vehicle, 2 pedestrian, 3 cyclist, 4 other)
    xyz: Tensor  # [N, 91, 3] float32, logged (zeros where invalid)
    heading: Tensor  # [N, 91]
    valid: Tensor  # [N, 91] bool
    size: Tensor  # [N, 3] length, width, height at the current step
    road_edges: RoadEdges | None
    lights: TrafficLightMap


@dataclass(frozen=True)
class Features:
    """Official ``MetricFeatures`` fields; R = 1 for the log, the number of rollouts for sims."""

    object_id: Tensor  # [E]
    object_type: Tensor  # [R, E]
    valid: Tensor  # [R, E, T]
    average_displacement_error: Tensor  # [R, E]
    linear_speed: Tensor  # [R, E, T]
    linear_acceleration: Tensor
    angular_speed: Tensor
    angular_acceleration: Tensor
    distance_to_nearest_object: Tensor
    collision_per_step: Tensor
    time_to_collision: Tensor
    distance_to_road_edge: Tensor
    offroad_per_step: Tensor
    traffic_light_violation_per_step: Tensor

    def to_numpy(self) -> dict:
        return {f.name: getattr(self, f.name).detach().cpu().numpy() for f in fields(self)}


def prepare_context(scn: Scenario, b: int = 0, device: torch.device | str | None = None) -> WosacContext:
    """Per-scene WOSAC inputs from scene ``b`` of a Scenario (raises DataError if unusable)."""
    a = scn.agents
    sim = (a.mask[b] & a.valid[b, :, CURRENT_INDEX]).nonzero()[:, 0]
    if sim.numel() == 0:
        raise DataError(f"scenario {scn.scenario_id[b]}: no track is valid at step {CURRENT_INDEX}")
    ev = (a.is_sdc[b, sim] | a.to_predict[b, sim]).nonzero()[:, 0]
    if ev.numel() == 0:
        raise DataError(f"scenario {scn.scenario_id[b]}: no SDC or tracks_to_predict among the sim agents")
    ids = a.object_id[b, sim]
    ev = ev[torch.argsort(ids[ev])]
    edges = scene_road_edges(scn.map, b)
    dev = device if device is not None else scn.device
    return WosacContext(
        scn.scenario_id[b],
        ids.to(dev),
        ev.to(dev),
        (a.kind[b, sim[ev]] + 1).to(dev),
        a.xyz[b, sim].float().to(dev),
        a.heading[b, sim].float().to(dev),
        a.valid[b, sim].to(dev),
        a.size[b, sim].float().to(dev),
        edges.to(dev) if edges is not None else None,
        traffic_light_map_from_scenario(scn, b),
    )


def align_rollouts(ctx: WosacContext, object_ids: Tensor, *arrays: Tensor) -> list[Tensor]:
    """Reorder rollout arrays [R, N', ...] given in ``object_ids`` order to ``ctx.sim_ids`` order.
    Raises DataError when the ids are not exactly the scene's sim agents."""
    ids = object_ids.to(ctx.sim_ids.device).long()
    if ids.numel() != ctx.sim_ids.numel() or set(ids.tolist()) != set(ctx.sim_ids.tolist()):
        missing = sorted(set(ctx.sim_ids.tolist()) - set(ids.tolist()))
        extra = sorted(set(ids.tolist()) - set(ctx.sim_ids.tolist()))
        raise DataError(
            f"scenario {ctx.scenario_id}: rollout object_ids must be the {ctx.sim_ids.numel()} "
            f"tracks valid at step {CURRENT_INDEX}; missing {missing[:10]}, unexpected {extra[:10]}"
        )
    order = (ids[None, :] == ctx.sim_ids[:, None]).float().argmax(1)
    return [x[:, order] for x in arrays]


def compute_features(
    ctx: WosacContext, xyz: Tensor, heading: Tensor, valid: Tensor | None = None
) -> Features:
    """Features of R joint futures. xyz [R, N, 80, 3], heading [R, N, 80] (sim_ids order);
    valid [R, N, 80] (None: all valid, as for submissions)."""
    r, n, t = heading.shape
    if t != NUM_FUTURE_STEPS or n != ctx.sim_ids.numel():
        raise DataError(
            f"scenario {ctx.scenario_id}: rollouts must be [R, {ctx.sim_ids.numel()}, "
            f"{NUM_FUTURE_STEPS}], got {tuple(heading.shape)}"
        )
    if ctx.road_edges is None:
        raise DataError(
            f"scenario {ctx.scenario_id}: no road edge with >= 2 points (WOSAC needs them for off-road)"
        )
    dev = ctx.xyz.device
    xyz, heading = xyz.to(dev, torch.float32), heading.to(dev, torch.float32)
    fut_valid = torch.ones(r, n, t, dtype=torch.bool, device=dev) if valid is None else valid.to(dev)
    full_xyz = torch.cat([ctx.xyz[None, :, :H].expand(r, -1, -1, -1), xyz], 2)  # [R, N, 91, 3]
    full_h = torch.cat([ctx.heading[None, :, :H].expand(r, -1, -1), heading], 2)
    full_v = torch.cat([ctx.valid[None, :, :H].expand(r, -1, -1), fut_valid], 2)
    ev = ctx.eval_pos
    e_xyz, e_h = full_xyz[:, ev], full_h[:, ev]
    # Displacement error over all 91 steps where the log is valid (history contributes zeros).
    err = torch.linalg.vector_norm(e_xyz - ctx.xyz[None, ev], dim=-1)
    lv = ctx.valid[ev][None]
    ade = torch.where(lv, err, 0.0).sum(-1) / lv.float().sum(-1)
    kin = kinematic_features(e_xyz[..., 0], e_xyz[..., 1], e_xyz[..., 2], e_h, DT)
    kin = [k[..., H:] for k in kin]
    size2 = ctx.size[:, :2]
    fut = slice(H, None)
    dist_obj = distance_to_nearest_object(
        full_xyz[:, :, fut, :2], full_h[:, :, fut], size2, full_v[:, :, fut], ev
    )
    zeros = torch.zeros_like(full_xyz[..., 0])
    speed_all = kinematic_features(full_xyz[..., 0], full_xyz[..., 1], zeros, full_h, DT)[0]
    ttc = time_to_collision(
        full_xyz[:, :, fut, :2], full_h[:, :, fut], size2, speed_all[:, :, fut], full_v[:, :, fut], ev
    )
    e_valid = full_v[:, ev, fut]
    dist_edge = box_distance_to_road_edge(
        e_xyz[:, :, fut], e_h[:, :, fut], ctx.size[ev][None, :, None], ctx.road_edges, e_valid
    )
    tl = red_light_violations(e_xyz[..., :2], full_v[:, ev], ctx.lights, from_step=H)[..., fut]
    return Features(
        object_id=ctx.sim_ids[ev],
        object_type=ctx.object_type[None].expand(r, -1),
        valid=e_valid,
        average_displacement_error=ade,
        linear_speed=kin[0],
        linear_acceleration=kin[1],
        angular_speed=kin[2],
        angular_acceleration=kin[3],
        distance_to_nearest_object=dist_obj,
        collision_per_step=dist_obj < 0.0,
        time_to_collision=ttc,
        distance_to_road_edge=dist_edge,
        offroad_per_step=dist_edge > 0.0,
        traffic_light_violation_per_step=tl,
    )


def log_features(ctx: WosacContext) -> Features:
    """Features of the logged future (R = 1), with the log's validity."""
    return compute_features(ctx, ctx.xyz[None, :, H:], ctx.heading[None, :, H:], ctx.valid[None, :, H:])


def wosac_features(
    scn: Scenario,
    x: Tensor,
    y: Tensor,
    z: Tensor,
    heading: Tensor,
    object_ids: Tensor,
    ctx: WosacContext | None = None,
) -> Features:
    """Features of R rollouts of scene 0 of ``scn``. x, y, z, heading [R, N, 80] in the order of
    ``object_ids [N]`` (any order of the scene's sim agents)."""
    ctx = ctx if ctx is not None else prepare_context(scn)
    xyz = torch.stack([torch.as_tensor(x), torch.as_tensor(y), torch.as_tensor(z)], -1)
    xyz, heading = align_rollouts(ctx, torch.as_tensor(object_ids), xyz, torch.as_tensor(heading))
    return compute_features(ctx, xyz, heading)
