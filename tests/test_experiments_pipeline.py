"""The demo / reproduce pipeline end to end on the smoke profile (tiny model, a few scenes)."""

import dataclasses
import json
import shutil

import pytest
import torch

from grbo.experiments.pipeline import Pipeline
from grbo.experiments.profiles import get_profile

pytestmark = pytest.mark.slow


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the parallel run's processes get 1 thread each: equal arithmetic
    yield
    torch.set_num_threads(n)


def test_smoke_pipeline_writes_every_artifact_and_resumes(tmp_path, capsys, one_thread):
    out = tmp_path / "run"
    profile = dataclasses.replace(get_profile("smoke"), beta_sweep=(0.5,), grbo_seeds=(1,))
    res = Pipeline(profile, out).run()
    summary = json.loads((out / "summary.json").read_text())
    rows = {(r["method"], r["split"]): r for r in summary["rows"]}
    assert set(rows) == {("imitation", "val"), ("grbo", "val"), ("imitation", "safety_critical"),
                         ("grbo", "safety_critical")}
    for r in rows.values():
        assert 0.0 <= r["collision_rate"] <= 1.0 and 0.0 < r["realism_meta_metric"] < 1.0
        assert r["rollouts"] == 2
    assert rows[("imitation", "val")]["scenes"] == 3 and rows[("imitation", "safety_critical")]["scenes"] == 1
    tables = (out / "tables.md").read_text()
    assert "| imitation |" in tables and "| grbo |" in tables and "safety-critical" in tables
    assert res["gifs"] and all((out / "rollouts").glob("*.gif"))
    assert any(p.suffix == ".png" for p in (out / "curves").iterdir())
    # the beta sweep: the main GRBO run (beta 0.1) and the sweep run, evaluated on val, tabled, plotted
    sweep = summary["beta_sweep"]
    assert [(p["beta"], p["default"]) for p in sweep] == [(0.1, True), (0.5, False)]
    assert sweep[0]["collision_rate"] == pytest.approx(rows[("grbo", "val")]["collision_rate"])
    assert all(0.0 < p["realism_meta_metric"] < 1.0 and p["scenes"] == 3 for p in sweep)
    assert "Beta sweep" in tables and "| 0.5 |" in tables and "| 0.1 (default) |" in tables
    assert (out / "curves" / "beta_sweep.png").stat().st_size > 1000
    assert (out / "runs" / "grbo_beta0.5" / "config.yaml").read_text().count("beta: 0.5") == 1
    # a second training seed of the GRBO row, with the spread over both
    seeds = summary["grbo_seeds"]
    assert [(p["seed"], p["default"]) for p in seeds] == [(0, True), (1, False)]
    assert "seed: 1" in (out / "runs" / "grbo_seed1" / "config.yaml").read_text()
    assert "| mean +- std (2 runs) |" in tables
    # a second run resumes: every stage is skipped
    capsys.readouterr()
    Pipeline(profile, out).run()
    log = capsys.readouterr().out
    assert log.count("skipped") == 10 and "running" not in log
    # the same stages in 2 processes after the same pre-training give the same numbers
    par = tmp_path / "parallel"
    (par / "stages").mkdir(parents=True)
    for name in ("data", "pretrain"):
        shutil.copy(out / "stages" / f"{name}.json", par / "stages")
    assert Pipeline(profile, par).chains() == ["imitation", "grbo", "grbo_beta0.5", "grbo_seed1"]
    Pipeline(profile, par).run(jobs=2)
    log = capsys.readouterr().out
    assert "4 chains in 2 processes (1 threads, 1 eval workers each)" in log
    assert log.count("stage posttrain_grbo: done earlier, skipped") == 1  # the ordered pass only reads
    par_summary = json.loads((par / "summary.json").read_text())
    for key in ("rows", "beta_sweep", "grbo_seeds"):
        assert par_summary[key] == summary[key]
