"""The optional official-metrics bridge: a clear error without waymo-open-dataset, and (with a
stand-in package built from grbo's own protos) the data it hands to Waymo's functions."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import struct_pb2, wrappers_pb2

from grbo.data import womd_proto as P
from grbo.errors import ConfigError, DataError, GrboError
from grbo.metrics import official

SHARED = Path(__file__).resolve().parents[2] / "shared"
SCENE = SHARED / "data" / "womd" / "wod_637f20cafde22ff8.tfrecord"
ROLLOUTS = SHARED / "testvectors" / "wosac" / "637f20cafde22ff8__waymo_test_submission.npz"
OFFICIAL = [
    "waymo_open_dataset",
    "waymo_open_dataset.protos",
    "waymo_open_dataset.utils",
    "waymo_open_dataset.utils.sim_agents",
    "waymo_open_dataset.wdl_limited",
    "waymo_open_dataset.wdl_limited.sim_agents_metrics",
]


def test_missing_package_raises_a_clear_error(monkeypatch):
    for name in OFFICIAL:
        monkeypatch.setitem(sys.modules, name, None)  # "import waymo_open_dataset" now fails
    assert official.official_available() is False
    arrays = {k: np.zeros((32, 1, 80), np.float32) for k in ("x", "y", "z", "heading")}
    arrays["object_ids"] = np.array([1])
    for call in (
        lambda: official.official_scene_metrics(b"", arrays, "2025"),
        lambda: official.official_config("2024"),
        official.official_modules,
    ):
        with pytest.raises(GrboError, match=r"pip install grbo\[official\]"):
            call()


def _stand_in(monkeypatch, folder: Path, calls: dict) -> None:
    """A fake waymo_open_dataset whose protos are grbo's (same wire format) and whose metric
    functions record their inputs: the mean x as 'metric', the config weight as 'bucket'."""
    mods = {name: types.ModuleType(name) for name in OFFICIAL}
    leaf = {
        n: types.ModuleType(n)
        for n in (
            "scenario_pb2",
            "sim_agents_submission_pb2",
            "sim_agents_metrics_pb2",
            "submission_specs",
            "metrics",
        )
    }
    leaf["scenario_pb2"].Scenario = P.Scenario
    leaf["sim_agents_submission_pb2"].ScenarioRollouts = P.ScenarioRollouts
    leaf["sim_agents_metrics_pb2"].SimAgentMetricsConfig = struct_pb2.Struct

    def validate(sr, scenario):
        calls["validated"] = (sr.scenario_id, scenario.scenario_id)
        if len(sr.joint_scenes) != 32:
            raise ValueError(f"Incorrect number of parallel simulations. (Actual: {len(sr.joint_scenes)})")

    def compute(cfg, scenario, sr):
        calls["sr"] = sr
        return wrappers_pb2.DoubleValue(
            value=float(
                np.mean([v for js in sr.joint_scenes for t in js.simulated_trajectories for v in t.center_x])
            )
        )

    leaf["submission_specs"].validate_scenario_rollouts = validate
    leaf["metrics"].compute_scenario_metrics_for_bundle = compute
    leaf["metrics"].aggregate_metrics_to_buckets = lambda cfg, m: wrappers_pb2.DoubleValue(
        value=cfg.fields["weight"].number_value
    )
    leaf["metrics"].__file__ = str(folder / "metrics.py")
    mods["waymo_open_dataset.protos"].scenario_pb2 = leaf["scenario_pb2"]
    mods["waymo_open_dataset.protos"].sim_agents_submission_pb2 = leaf["sim_agents_submission_pb2"]
    mods["waymo_open_dataset.protos"].sim_agents_metrics_pb2 = leaf["sim_agents_metrics_pb2"]
    mods["waymo_open_dataset.utils.sim_agents"].submission_specs = leaf["submission_specs"]
    mods["waymo_open_dataset.wdl_limited.sim_agents_metrics"].metrics = leaf["metrics"]
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    (folder / official.CONFIG_FILES["2025"]).write_text(
        'fields { key: "weight" value { number_value: 0.25 } }\n'
    )


@pytest.mark.skipif(
    not (SCENE.exists() and ROLLOUTS.exists()), reason="shared WOMD data / test vectors absent"
)
def test_bridge_hands_the_same_rollouts_to_the_official_code(monkeypatch, tmp_path):
    calls: dict = {}
    _stand_in(monkeypatch, tmp_path, calls)
    assert official.official_available() is True
    with np.load(ROLLOUTS, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    raw = official.read_scenario_bytes(SCENE, "637f20cafde22ff8")
    out = official.official_scene_metrics(raw, arrays, "2025")
    assert calls["validated"] == ("637f20cafde22ff8", "637f20cafde22ff8")
    sr = calls["sr"]
    assert len(sr.joint_scenes) == 32 and all(len(js.simulated_trajectories) == 50 for js in sr.joint_scenes)
    t = sr.joint_scenes[5].simulated_trajectories[7]
    assert t.object_id == int(arrays["object_ids"][7])
    assert np.array_equal(np.array(t.center_y, np.float32), arrays["y"][5, 7])
    assert np.array_equal(np.array(t.heading, np.float32), arrays["heading"][5, 7])
    assert out["sim_agent_metrics"]["value"] == pytest.approx(
        float(arrays["x"].astype(np.float64).mean()), rel=1e-9
    )
    assert out["bucketed_metrics"] == {"value": 0.25}
    # a ScenarioRollouts proto (here grbo's own) is handed over through its wire bytes
    again = official.official_scene_metrics(raw, sr, "2025")
    assert again == out
    short = {**arrays, **{k: arrays[k][:31] for k in ("x", "y", "z", "heading")}}
    with pytest.raises(DataError, match="official submission check failed.*Actual: 31"):
        official.official_scene_metrics(raw, short, "2025")
    with pytest.raises(DataError, match=r"x has shape \(32, 50, 79\), expected \[G, 50 \(object_ids\), 80\]"):
        official.official_scene_metrics(raw, {**arrays, "x": arrays["x"][:, :, :79]}, "2025")
    with pytest.raises(
        ConfigError,
        match=r"challenge_2024_config.textproto is not in this.*"
        r"challenge_2025_sim_agents_config.textproto",
    ):
        official.official_config("2024")
    cfg = tmp_path / "mine.textproto"
    cfg.write_text('fields { key: "weight" value { number_value: 2.0 } }\n')
    assert official.official_scene_metrics(raw, arrays, str(cfg))["bucketed_metrics"] == {"value": 2.0}
