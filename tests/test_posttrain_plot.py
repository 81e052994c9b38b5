"""grbo.viz.curves: reading run folders, the beta sweep points, and the PNGs it writes."""

from __future__ import annotations

import json

import pytest

from grbo.errors import DataError
from grbo.viz.curves import beta_sweep_points, plot_runs, read_run


def _run(tmp_path, name: str, beta: float, coll: list[float], evaluated: dict | None = None, method: str = "grbo"):
    d = tmp_path / name
    d.mkdir()
    rows = ["step,iteration,rollout/collision_rate,train/kl,time/update_s"]
    rows += [f"{i},{i},{c},{0.01 * i},0.5" for i, c in enumerate(coll)]
    (d / "metrics.csv").write_text("\n".join(rows) + "\n")
    (d / "config.yaml").write_text(f"method: {method}\nbeta: {beta}\n")
    if evaluated is not None:
        (d / "eval").mkdir()
        (d / "eval" / "summary.json").write_text(json.dumps({"aggregate": evaluated}))
    return d


def test_beta_sweep_uses_evaluation_results_when_every_run_has_them(tmp_path):
    runs = [_run(tmp_path, "b01", 0.1, [0.3, 0.2], {"collision_rate": 0.05, "realism_meta_metric": 0.74}),
            _run(tmp_path, "b001", 0.01, [0.3, 0.1], {"collision_rate": 0.03, "realism_meta_metric": 0.72})]
    points, evaluated = beta_sweep_points([read_run(r) for r in runs])
    assert evaluated
    assert [(p["beta"], p["collision"], p["realism"]) for p in points] == [(0.1, 0.05, 0.74), (0.01, 0.03, 0.72)]
    # without evaluation results: training proxies (mean of the last 5 logged collision rates, KL)
    runs.append(_run(tmp_path, "b1", 1.0, [0.4, 0.3, 0.2]))
    points, evaluated = beta_sweep_points([read_run(r) for r in runs])
    assert not evaluated
    assert points[2]["collision"] == pytest.approx(0.3) and points[2]["realism"] == pytest.approx(0.01)
    written = plot_runs(runs, tmp_path / "plots")
    names = sorted(p.name for p in written)
    assert names == ["beta_sweep.png", "overview.png", "rollout_collision_rate.png", "time_update_s.png",
                     "train_kl.png"]
    assert all(p.stat().st_size > 1000 for p in written)


def test_no_beta_sweep_from_other_methods_or_one_beta(tmp_path):
    # a CAT-K and a REINFORCE run carry the default beta too: they are not points of a sweep
    runs = [_run(tmp_path, "grbo", 0.1, [0.3, 0.2]), _run(tmp_path, "catk", 0.1, [0.5], method="catk"),
            _run(tmp_path, "reinforce", 0.1, [0.6], method="reinforce"), _run(tmp_path, "grbo2", 0.1, [0.4])]
    points, _ = beta_sweep_points([read_run(r) for r in runs])
    assert [p["name"] for p in points] == ["grbo", "grbo2"]
    names = {p.name for p in plot_runs(runs, tmp_path / "plots")}
    assert "beta_sweep.png" not in names and "overview.png" in names


def test_missing_metrics_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="no metrics.csv"):
        read_run(tmp_path)
