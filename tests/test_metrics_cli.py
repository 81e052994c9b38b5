"""``grbo metrics wosac`` end to end on the shared test scene."""

from __future__ import annotations

import json

import pytest
from wosac_vectors import SCENE_ID, require_vectors

from grbo.cli.main import main


def test_metrics_wosac_json_matches_official(capsys):
    root = require_vectors()
    rc = main(
        [
            "metrics",
            "wosac",
            "--scenario",
            str(root / f"scenario_{SCENE_ID}.tfrecord"),
            "--rollouts",
            str(root / f"{SCENE_ID}__constant_velocity.npz"),
            "--config",
            "2024",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    ref = json.loads((root / f"{SCENE_ID}__constant_velocity.json").read_text())["metrics"]["challenge_2024"]
    assert out["sim_agent_metrics"]["metametric"] == pytest.approx(
        ref["sim_agent_metrics"]["metametric"], abs=1e-4
    )
    assert (
        out["bucketed_metrics"]["simulated_offroad_rate"] == ref["bucketed_metrics"]["simulated_offroad_rate"]
    )
    assert set(out["bucketed_metrics"]) == set(ref["bucketed_metrics"])


def test_metrics_wosac_bad_rollouts_give_a_clear_error(tmp_path, capsys):
    import numpy as np

    root = require_vectors()
    bad = tmp_path / "bad.npz"
    np.savez(
        bad,
        x=np.zeros((2, 3, 80), np.float32),
        y=np.zeros((2, 3, 80), np.float32),
        z=np.zeros((2, 3, 80), np.float32),
        heading=np.zeros((2, 3, 80), np.float32),
        object_ids=np.array([1, 2, 3]),
    )
    rc = main(
        [
            "metrics",
            "wosac",
            "--scenario",
            str(root / f"scenario_{SCENE_ID}.tfrecord"),
            "--rollouts",
            str(bad),
        ]
    )
    assert rc == 2
    assert "object_ids must be the 50 tracks valid at step 10" in capsys.readouterr().err
