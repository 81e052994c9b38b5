"""Open-loop WOSAC evaluation end to end on real scenes with a tiny untrained policy."""

import json

import numpy as np
import pytest
from conftest import WOMD

from grbo.cli.main import main

FILES = ["gpudrive_bada21415c031740.tfrecord", "smart_1d71990efc3c6c0e.tfrecord"]
pytestmark = pytest.mark.skipif(not WOMD.exists(), reason="../shared/data/womd not present")


def _evaluate(ckpt, out, *extra):
    return main(["evaluate", "--checkpoint", str(ckpt), "--data", *[str(WOMD / f) for f in FILES],
                 "--out", str(out), "--rollouts", "4", "--k", "8", *extra])


def test_evaluate_writes_paper_metrics_and_a_reproducible_subset(tiny_checkpoint, tmp_path):
    assert _evaluate(tiny_checkpoint, tmp_path / "all", "--select-safety-critical", "0.5") == 0
    res = json.loads((tmp_path / "all" / "metrics.json").read_text())
    rows = {r["scenario_id"]: r for r in res["per_scene"]}
    assert set(rows) == {"bada21415c031740", "1d71990efc3c6c0e"}
    for r in rows.values():
        for key in ("collision_rate", "realism_meta_metric", "kinematic", "interactive", "map_based"):
            assert 0.0 <= r[key] <= 1.0, (key, r[key])
        # the meta-metric is the official weighted sum of the likelihoods (2025 weights)
        w = r["wosac/linear_speed_likelihood"] * 0.05 + r["wosac/offroad_indication_likelihood"] * 0.25
        assert r["realism_meta_metric"] > w
    agg = res["aggregate"]
    assert agg["collision_rate"] == pytest.approx(np.mean([r["collision_rate"] for r in rows.values()]))
    chosen = json.loads((tmp_path / "all" / "safety_critical.json").read_text())["scenario_ids"]
    assert len(chosen) == 1
    assert rows[chosen[0]]["collision_rate"] == max(r["collision_rate"] for r in rows.values())

    # the subset evaluation reproduces the same per-scene numbers (per-scene seeds) and compares
    assert _evaluate(tiny_checkpoint, tmp_path / "sub", "--subset", str(tmp_path / "all" / "safety_critical.json"),
                     "--baseline", str(tmp_path / "all")) == 0
    sub = json.loads((tmp_path / "sub" / "metrics.json").read_text())
    assert [r["scenario_id"] for r in sub["per_scene"]] == chosen
    assert sub["per_scene"][0]["realism_meta_metric"] == rows[chosen[0]]["realism_meta_metric"]
    assert "relative_to_baseline" in sub
    assert "(+" in (tmp_path / "sub" / "table.md").read_text() or "(-" in (tmp_path / "sub" / "table.md").read_text()


def test_evaluate_names_a_missing_subset_scene(tiny_checkpoint, tmp_path, capsys):
    lst = tmp_path / "list.txt"
    lst.write_text("does_not_exist\n")
    assert _evaluate(tiny_checkpoint, tmp_path / "x", "--subset", str(lst)) == 2
    assert "does_not_exist" in capsys.readouterr().err


def test_worker_processes_give_the_same_rows(tiny_checkpoint, tmp_path):
    assert _evaluate(tiny_checkpoint, tmp_path / "one") == 0
    assert _evaluate(tiny_checkpoint, tmp_path / "two", "--workers", "2") == 0
    one = json.loads((tmp_path / "one" / "metrics.json").read_text())["per_scene"]
    two = json.loads((tmp_path / "two" / "metrics.json").read_text())["per_scene"]
    assert [r["scenario_id"] for r in one] == [r["scenario_id"] for r in two]
    for a, b in zip(one, two):
        assert a["realism_meta_metric"] == pytest.approx(b["realism_meta_metric"], abs=1e-6)
        assert a["collision_rate"] == b["collision_rate"]
