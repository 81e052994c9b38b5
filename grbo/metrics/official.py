"""Optional bridge to the official WOSAC metrics (Waymo's ``waymo-open-dataset`` package).

grbo's own metrics (``grbo.metrics.realism.wosac_metrics``) reproduce the official ones without
TensorFlow and much faster. For the canonical numbers, install the extra (it brings TensorFlow)::

    pip install grbo[official]

and score the same rollouts with Waymo's code::

    from grbo.metrics.official import official_scene_metrics, read_scenario_bytes
    raw = read_scenario_bytes("scene.tfrecord")                 # the serialized Scenario proto
    m = official_scene_metrics(raw, arrays, config="2025")       # arrays: x, y, z, heading, object_ids

``arrays`` is the layout of the WOSAC test vectors and of ``grbo.evaluation.openloop``:
``x, y, z, heading`` float32 [32, N, 80] (scene frame, metres / radians, steps 11..90) and
``object_ids`` [N]; a ``ScenarioRollouts`` proto (grbo's or Waymo's) is accepted too. The result
has grbo's layout, ``{"sim_agent_metrics": {...}, "bucketed_metrics": {...}}`` with the official
field names, so the two can be compared key by key. Without the package every entry point
raises a ``GrboError`` that says how to install it; nothing else in grbo needs it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from grbo.constants import NUM_FUTURE_STEPS
from grbo.errors import ConfigError, DataError, GrboError

INSTALL_HINT = "pip install grbo[official]"
# grbo config name -> config file shipped in waymo_open_dataset/wdl_limited/sim_agents_metrics/
CONFIG_FILES = {
    "2025": "challenge_2025_sim_agents_config.textproto",
    "2024": "challenge_2024_config.textproto",
}


def official_modules() -> SimpleNamespace:
    """The official modules (``scenario_pb2``, ``submission_pb2``, ``metrics_pb2``, ``specs``,
    ``metrics``); GrboError with the install command when the package is missing or broken."""
    try:
        from waymo_open_dataset.protos import scenario_pb2, sim_agents_metrics_pb2, sim_agents_submission_pb2
        from waymo_open_dataset.utils.sim_agents import submission_specs
        from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics
    except ImportError as e:
        raise GrboError(
            f"the official WOSAC metrics need Waymo's waymo-open-dataset package, which is not "
            f"importable here ({e}); install it with `{INSTALL_HINT}` (it brings TensorFlow). "
            f"grbo's own metrics (grbo metrics wosac) need no extra"
        ) from None
    except Exception as e:  # noqa: BLE001 (a TensorFlow / protobuf mismatch fails in many ways)
        raise GrboError(
            f"waymo-open-dataset is installed but failed to import ({type(e).__name__}: {e}); "
            f"reinstall it with `{INSTALL_HINT}` in a fresh environment"
        ) from None
    return SimpleNamespace(
        scenario_pb2=scenario_pb2,
        submission_pb2=sim_agents_submission_pb2,
        metrics_pb2=sim_agents_metrics_pb2,
        specs=submission_specs,
        metrics=metrics,
    )


def official_available() -> bool:
    """True when the official package imports (never raises)."""
    try:
        official_modules()
    except GrboError:
        return False
    return True


def official_config(config: Any = "2025") -> Any:
    """The official ``SimAgentMetricsConfig``: ``"2025"`` / ``"2024"`` (the config files shipped
    with the package), a path to a ``.textproto``, or a config proto (returned as is)."""
    w = official_modules()
    if isinstance(config, w.metrics_pb2.SimAgentMetricsConfig):
        return config
    from google.protobuf import text_format

    name = str(config)
    if name in CONFIG_FILES:
        folder = Path(w.metrics.__file__).parent
        path = folder / CONFIG_FILES[name]
        if not path.is_file():
            found = sorted(p.name for p in folder.glob("*.textproto"))
            raise ConfigError(
                f"WOSAC config {name!r}: {path} is not in this waymo-open-dataset version "
                f"(it ships {found}); pass the path of a config .textproto instead"
            )
    else:
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"WOSAC config {name!r}: not one of {sorted(CONFIG_FILES)} and not a file")
    cfg = w.metrics_pb2.SimAgentMetricsConfig()
    try:
        text_format.Parse(path.read_text(), cfg)
    except text_format.ParseError as e:
        raise ConfigError(f"{path}: not a SimAgentMetricsConfig textproto ({e})") from None
    return cfg


def read_scenario_bytes(path: str | os.PathLike, scenario_id: str | None = None) -> bytes:
    """The serialized ``Scenario`` proto of ``scenario_id`` (default: the first) in a TFRecord."""
    from grbo.data import womd_proto as P
    from grbo.data.tfrecord import iter_records

    for rec in iter_records(path):
        if scenario_id is None or P.Scenario.FromString(rec.data).scenario_id == scenario_id:
            return rec.data
    raise DataError(f"{path}: no scenario with id {scenario_id!r}")


def official_rollouts(scenario_id: str, rollouts: Any) -> Any:
    """Waymo's ``ScenarioRollouts`` from WOSAC arrays (x, y, z, heading [G, N, 80], object_ids
    [N]) or from any ``ScenarioRollouts`` proto (re-parsed through its wire bytes)."""
    w = official_modules()
    if hasattr(rollouts, "SerializeToString"):
        return w.submission_pb2.ScenarioRollouts.FromString(rollouts.SerializeToString())
    if not isinstance(rollouts, Mapping):
        raise DataError(
            f"scenario {scenario_id}: rollouts must be a mapping of arrays or a ScenarioRollouts "
            f"proto, not {type(rollouts).__name__}"
        )
    missing = [k for k in ("x", "y", "z", "heading", "object_ids") if k not in rollouts]
    if missing:
        raise DataError(f"scenario {scenario_id}: rollout arrays lack {missing}")
    ids = np.asarray(rollouts["object_ids"]).reshape(-1)
    parts = [np.asarray(rollouts[k], dtype=np.float32) for k in ("x", "y", "z", "heading")]
    for name, a in zip(("x", "y", "z", "heading"), parts):
        if a.shape != parts[0].shape or a.ndim != 3 or a.shape[1:] != (ids.shape[0], NUM_FUTURE_STEPS):
            raise DataError(
                f"scenario {scenario_id}: {name} has shape {a.shape}, expected "
                f"[G, {ids.shape[0]} (object_ids), {NUM_FUTURE_STEPS}] like x"
            )
    traj = np.stack(parts, -1)
    out = w.submission_pb2.ScenarioRollouts(scenario_id=scenario_id)
    for g in range(traj.shape[0]):
        scene = out.joint_scenes.add()
        for n, oid in enumerate(ids.tolist()):
            t = traj[g, n]
            scene.simulated_trajectories.add(
                center_x=t[:, 0].tolist(),
                center_y=t[:, 1].tolist(),
                center_z=t[:, 2].tolist(),
                heading=t[:, 3].tolist(),
                object_id=int(oid),
            )
    return out


def official_scene_metrics(
    scenario_bytes: bytes, rollouts_arrays: Any, config: Any = "2025"
) -> dict[str, Any]:
    """Score one scene's rollouts with Waymo's own code.

    scenario_bytes: the serialized ``Scenario`` proto (``read_scenario_bytes``). rollouts_arrays:
    WOSAC arrays or a ``ScenarioRollouts`` proto (see ``official_rollouts``); the official rules
    are checked first (32 joint scenes, 80 steps, exactly the agents valid at step 10).
    Returns ``{"sim_agent_metrics": {field: value}, "bucketed_metrics": {field: value}}``.
    """
    w = official_modules()
    cfg = official_config(config)
    try:
        scenario = w.scenario_pb2.Scenario.FromString(bytes(scenario_bytes))
    except Exception as e:  # noqa: BLE001 (DecodeError / upb RuntimeError)
        raise DataError(f"scenario_bytes: not a serialized Scenario proto ({e})") from None
    sr = official_rollouts(scenario.scenario_id, rollouts_arrays)
    if sr.scenario_id != scenario.scenario_id:
        raise DataError(f"rollouts are for scenario {sr.scenario_id}, the scenario is {scenario.scenario_id}")
    try:
        w.specs.validate_scenario_rollouts(sr, scenario)
    except ValueError as e:
        raise DataError(f"scenario {scenario.scenario_id}: official submission check failed: {e}") from None
    scene = w.metrics.compute_scenario_metrics_for_bundle(cfg, scenario, sr)
    bucketed = w.metrics.aggregate_metrics_to_buckets(cfg, scene)
    return {"sim_agent_metrics": _fields(scene), "bucketed_metrics": _fields(bucketed)}


def _fields(msg: Any) -> dict[str, Any]:
    """Every declared field of a metrics proto as plain Python values (floats as float)."""
    out: dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        value = getattr(msg, f.name)
        out[f.name] = float(value) if isinstance(value, (float, np.floating)) else value
    return out
