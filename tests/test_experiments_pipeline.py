"""The demo / reproduce pipeline end to end on the smoke profile (tiny model, a few scenes)."""

import json

import pytest

from grbo.experiments.pipeline import Pipeline
from grbo.experiments.profiles import get_profile

pytestmark = pytest.mark.slow


def test_smoke_pipeline_writes_every_artifact_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    res = Pipeline(get_profile("smoke"), out).run()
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
    # a second run resumes: every stage is skipped
    capsys.readouterr()
    Pipeline(get_profile("smoke"), out).run()
    log = capsys.readouterr().out
    assert log.count("skipped") == 6 and "running" not in log
