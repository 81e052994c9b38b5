"""WOSAC realism metrics: configs, scene-level metrics, buckets and dataset aggregation.

Field names are those of the official ``SimAgentMetrics`` and ``SimAgentsBucketedMetrics``
protos. Configs are the 2025 sim-agents challenge config, the 2024 config (as applied by the
2025 code: TTC over vehicles only, traffic-light weight 0) and the config of the official
package's unit test. Numbers are kept as float32 like the proto fields.

    metrics = wosac_metrics(scn, rollouts, config="2025")      # one scene
    dataset = aggregate([metrics_1, metrics_2, ...])           # mean of every field
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from grbo.data.scenario import Scenario
from grbo.errors import ConfigError, DataError
from grbo.metrics import estimators
from grbo.metrics.features import (
    Features,
    WosacContext,
    align_rollouts,
    compute_features,
    log_features,
    prepare_context,
)
from grbo.sim.kinematics import kinematic_validity

BUCKETS = {
    "kinematic": ("linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration"),
    "interactive": ("distance_to_nearest_object", "collision_indication", "time_to_collision"),
    "map_based": ("distance_to_road_edge", "offroad_indication", "traffic_light_violation"),
}
FEATURE_NAMES = tuple(n for names in BUCKETS.values() for n in names)
SIM_AGENT_METRICS_FIELDS = (
    "scenario_id",
    "metametric",
    "average_displacement_error",
    "min_average_displacement_error",
    *(f"{n}_likelihood" for n in FEATURE_NAMES),
    "simulated_collision_rate",
    "simulated_offroad_rate",
    "simulated_traffic_light_violation_rate",
)
BUCKETED_FIELDS = (
    "realism_meta_metric",
    "kinematic_metrics",
    "interactive_metrics",
    "map_based_metrics",
    "min_ade",
    "simulated_collision_rate",
    "simulated_offroad_rate",
    "simulated_traffic_light_violation_rate",
)


def _f32(x: float) -> float:
    return float(np.float32(x))


@dataclass(frozen=True)
class FeatureConfig:
    """One feature's estimator (``histogram`` or ``bernoulli``) and meta-metric weight."""

    estimator: str
    weight: float
    min_val: float = 0.0
    max_val: float = 0.0
    num_bins: int = 0
    pseudocount: float = 0.1
    independent_timesteps: bool = True


def _h(weight: float, lo: float, hi: float, bins: int) -> FeatureConfig:
    return FeatureConfig("histogram", _f32(weight), _f32(lo), _f32(hi), bins, _f32(0.1), True)


def _b(weight: float) -> FeatureConfig:
    return FeatureConfig("bernoulli", _f32(weight), pseudocount=_f32(0.001), independent_timesteps=False)


_K2025 = {
    "linear_speed": (0.0, 25.0, 10),
    "linear_acceleration": (-12.0, 12.0, 11),
    "angular_speed": (-0.628, 0.628, 11),
    "angular_acceleration": (-3.14, 3.14, 11),
    "distance_to_nearest_object": (-5.0, 40.0, 10),
    "time_to_collision": (0.0, 5.0, 10),
    "distance_to_road_edge": (-20.0, 40.0, 10),
}
_K_UNIT = {
    "linear_speed": (0.0, 30.0, 10),
    "linear_acceleration": (0.0, 5.0, 10),
    "angular_speed": (0.0, 1.0, 10),
    "angular_acceleration": (0.0, 0.3, 10),
    "distance_to_nearest_object": (-5.0, 100.0, 10),
    "time_to_collision": (0.0, 5.0, 10),
    "distance_to_road_edge": (-5.0, 15.0, 10),
}
_W2025 = {
    "linear_speed": 0.05,
    "linear_acceleration": 0.05,
    "angular_speed": 0.05,
    "angular_acceleration": 0.05,
    "distance_to_nearest_object": 0.1,
    "collision_indication": 0.25,
    "time_to_collision": 0.1,
    "distance_to_road_edge": 0.05,
    "offroad_indication": 0.25,
    "traffic_light_violation": 0.05,
}
_W2024 = {**_W2025, "distance_to_road_edge": 0.1, "traffic_light_violation": 0.0}
_BERNOULLI = ("collision_indication", "offroad_indication", "traffic_light_violation")


def _config(bins: dict, weights: dict) -> dict[str, FeatureConfig]:
    return {n: _b(weights[n]) if n in _BERNOULLI else _h(weights[n], *bins[n]) for n in FEATURE_NAMES}


CONFIGS: dict[str, dict[str, FeatureConfig]] = {
    "2025": _config(_K2025, _W2025),
    "2024": _config(_K2025, _W2024),
    "waymo_unit_test": _config(_K_UNIT, dict.fromkeys(FEATURE_NAMES, 1.0)),
}
CONFIG_ALIASES = {
    "challenge_2025_sim_agents": "2025",
    "challenge_2024": "2024",
    "waymo_unit_test_config": "waymo_unit_test",
}


def get_config(config: str | dict[str, FeatureConfig]) -> dict[str, FeatureConfig]:
    """A config by name ('2025', '2024', 'waymo_unit_test' or the official names) or as given."""
    if isinstance(config, dict):
        return config
    name = CONFIG_ALIASES.get(str(config), str(config))
    if name not in CONFIGS:
        raise ConfigError(f"unknown WOSAC config {config!r}; expected one of {sorted(CONFIGS)}")
    return CONFIGS[name]


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    return torch.where(mask, x, torch.zeros_like(x)).sum() / mask.float().sum()


def log_likelihoods(cfg: dict[str, FeatureConfig], log: Features, sim: Features) -> dict[str, Tensor]:
    """Per-element log-likelihoods of the logged features: [E, T] for the 7 time series and [E]
    for the 3 indications (their masks are applied in ``scene_metrics``)."""
    valid = log.valid[0]
    out = {}
    for name in (
        "linear_speed",
        "linear_acceleration",
        "angular_speed",
        "angular_acceleration",
        "distance_to_nearest_object",
        "time_to_collision",
        "distance_to_road_edge",
    ):
        out[name] = estimators.log_likelihood_timeseries(cfg[name], getattr(log, name)[0], getattr(sim, name))
    is_vehicle = (log.object_type[0] == 1)[:, None]
    pairs = {
        "collision_indication": (log.collision_per_step, sim.collision_per_step, valid),
        "offroad_indication": (log.offroad_per_step, sim.offroad_per_step, valid),
        "traffic_light_violation": (
            log.traffic_light_violation_per_step,
            sim.traffic_light_violation_per_step,
            valid & is_vehicle,
        ),
    }
    for name, (lg, sm, mask) in pairs.items():
        out[name] = estimators.log_likelihood_scenario_level(
            cfg[name], (lg[0] & mask).any(-1), (sm & mask).any(-1)
        )
    return out


def scene_metrics(
    config: str | dict[str, FeatureConfig], log: Features, sim: Features, scenario_id: str = ""
) -> dict[str, Any]:
    """Official ``compute_scenario_metrics_for_features_bundle``: the ``SimAgentMetrics`` fields."""
    cfg = get_config(config)
    ll = log_likelihoods(cfg, log, sim)
    valid = log.valid[0]
    speed_valid, accel_valid = kinematic_validity(valid)
    vehicle_valid = valid & (log.object_type[0] == 1)[:, None]
    masks = {
        "linear_speed": speed_valid,
        "angular_speed": speed_valid,
        "linear_acceleration": accel_valid,
        "angular_acceleration": accel_valid,
        "distance_to_nearest_object": valid,
        "time_to_collision": vehicle_valid,
        "distance_to_road_edge": valid,
    }
    out: dict[str, Any] = {"scenario_id": scenario_id}
    ade = sim.average_displacement_error
    out["average_displacement_error"] = _f32(ade.mean().item())
    out["min_average_displacement_error"] = _f32(ade.mean(1).min().item())
    for name in FEATURE_NAMES:
        mean = ll[name].mean() if name in _BERNOULLI else _masked_mean(ll[name], masks[name])
        out[f"{name}_likelihood"] = _f32(torch.exp(mean).item())
    out["metametric"] = _f32(sum(cfg[n].weight * out[f"{n}_likelihood"] for n in FEATURE_NAMES))
    rates = simulated_rates(log, sim)
    out.update(rates)
    return {k: out[k] for k in SIM_AGENT_METRICS_FIELDS}


def simulated_rates(log: Features, sim: Features) -> dict[str, float]:
    """Fractions of (rollout, evaluated object) with a collision / off-road / red-light violation
    at any logged-valid step (the traffic-light rate is not restricted to vehicles)."""
    valid = log.valid
    out = {}
    for key, per_step in (
        ("simulated_collision_rate", sim.collision_per_step),
        ("simulated_offroad_rate", sim.offroad_per_step),
        ("simulated_traffic_light_violation_rate", sim.traffic_light_violation_per_step),
    ):
        hit = (per_step & valid).any(-1)
        out[key] = _f32(hit.sum().item() / hit.numel())
    return out


def bucketed_metrics(config: str | dict[str, FeatureConfig], metrics: dict[str, Any]) -> dict[str, float]:
    """Official ``aggregate_metrics_to_buckets``: the ``SimAgentsBucketedMetrics`` fields."""
    cfg = get_config(config)
    buckets = {}
    for bucket, names in BUCKETS.items():
        total = sum(cfg[n].weight for n in names)
        if total == 0:
            raise ConfigError(f"bucket {bucket!r} has zero total weight in this config")
        buckets[bucket] = _f32(sum(cfg[n].weight * metrics[f"{n}_likelihood"] for n in names) / total)
    return {
        "realism_meta_metric": metrics["metametric"],
        "kinematic_metrics": buckets["kinematic"],
        "interactive_metrics": buckets["interactive"],
        "map_based_metrics": buckets["map_based"],
        "min_ade": metrics["min_average_displacement_error"],
        "simulated_collision_rate": metrics["simulated_collision_rate"],
        "simulated_offroad_rate": metrics["simulated_offroad_rate"],
        "simulated_traffic_light_violation_rate": metrics["simulated_traffic_light_violation_rate"],
    }


def _as_tensor(v: Any) -> Tensor:
    return v if isinstance(v, Tensor) else torch.as_tensor(np.asarray(v))


def _rollout_arrays(rollouts: Any) -> tuple[Tensor, Tensor, Tensor]:
    """(xyz [R, N, 80, 3], heading [R, N, 80], object_ids [N]) from a mapping with x, y, z,
    heading, object_ids (the test-vector npz layout) or an object with those attributes."""
    get = (
        rollouts.__getitem__
        if hasattr(rollouts, "__getitem__") and not isinstance(rollouts, Tensor)
        else lambda k: getattr(rollouts, k)
    )
    try:
        x, y, z, h, ids = (_as_tensor(get(k)) for k in ("x", "y", "z", "heading", "object_ids"))
    except (KeyError, AttributeError) as exc:
        raise DataError(
            f"rollouts: missing field {exc} (need x, y, z, heading [R, N, 80] and object_ids [N])"
        ) from exc
    if x.dim() != 3 or not (x.shape == y.shape == z.shape == h.shape) or ids.shape != x.shape[1:2]:
        raise DataError(
            f"rollouts: x/y/z/heading must share a shape [R, N, 80] and object_ids be [N]; got "
            f"x {tuple(x.shape)}, heading {tuple(h.shape)}, object_ids {tuple(ids.shape)}"
        )
    return torch.stack([x, y, z], -1).float(), h.float(), ids.long().cpu()


def rollouts_from_traj(scn: Scenario, traj: Tensor, b: int = 0) -> dict[str, Tensor]:
    """Metrics input from rollout-engine trajectories of scene ``b``.

    traj [G, A, 80, 3] (x, y, heading at steps 11..90, the agent axis of ``scn``) -> dict with
    ``x, y, z, heading`` [G, N, 80] and ``object_ids`` [N] for the N sim agents (valid at step
    10); z is held at its step-10 value, as the engine is planar.
    """
    a = scn.agents
    sim = (a.mask[b] & a.valid[b, :, 10]).nonzero()[:, 0]
    t = traj[:, sim.to(traj.device)]
    z = a.xyz[b, sim, 10, 2].to(traj.device)[None, :, None].expand_as(t[..., 0])
    return {"x": t[..., 0], "y": t[..., 1], "z": z, "heading": t[..., 2], "object_ids": a.object_id[b, sim]}


def wosac_metrics(
    scn: Scenario,
    rollouts: Any,
    config: str = "2025",
    *,
    ctx: WosacContext | None = None,
    device: torch.device | str | None = None,
    return_features: bool = False,
) -> dict[str, Any]:
    """Official scene metrics of R rollouts of scene 0 of ``scn``.

    rollouts: mapping/object with ``x, y, z, heading`` [R, N, 80] and ``object_ids`` [N] (the
    sim agents, any order). Returns ``{"sim_agent_metrics": {...}, "bucketed_metrics": {...}}``
    (plus ``"features": (log, sim)`` with ``return_features``).
    """
    ctx = ctx if ctx is not None else prepare_context(scn, device=device)
    xyz, heading, ids = _rollout_arrays(rollouts)
    xyz, heading = align_rollouts(ctx, ids, xyz, heading)
    log, sim = log_features(ctx), compute_features(ctx, xyz, heading)
    metrics = scene_metrics(config, log, sim, ctx.scenario_id)
    out: dict[str, Any] = {
        "sim_agent_metrics": metrics,
        "bucketed_metrics": bucketed_metrics(config, metrics),
    }
    if return_features:
        out["features"] = (log, sim)
    return out


def aggregate(
    scene_metrics_list: list[dict[str, Any]], config: str | dict[str, FeatureConfig] = "2025"
) -> dict[str, Any]:
    """Dataset-level metrics: the mean of every ``SimAgentMetrics`` field over scenes (official
    ``aggregate_scenario_metrics``), then its buckets. Accepts the dicts of ``wosac_metrics`` or
    bare ``sim_agent_metrics`` dicts."""
    if not scene_metrics_list:
        raise ValueError("aggregate: no scene metrics")
    rows = [m.get("sim_agent_metrics", m) for m in scene_metrics_list]
    mean = {
        k: _f32(float(np.mean([r[k] for r in rows]))) for k in SIM_AGENT_METRICS_FIELDS if k != "scenario_id"
    }
    mean["scenario_id"] = ""
    metrics = {k: mean[k] for k in SIM_AGENT_METRICS_FIELDS}
    return {
        "sim_agent_metrics": metrics,
        "bucketed_metrics": bucketed_metrics(config, metrics),
        "num_scenes": len(rows),
    }
