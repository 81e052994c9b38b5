"""The closed-loop study writer (grbo.plan.study) and the ``grbo plan`` command line."""

from __future__ import annotations

import csv
import json

import pytest
from _plan_helpers import ConstantVelocityPolicy

from grbo.cli.main import main
from grbo.errors import ConfigError
from grbo.plan.fixtures import four_way_scene, grid_vocab
from grbo.plan.study import StudyConfig, markdown_table, parse_strategy, run_closed_loop_study
from grbo.sampling.best_of_n import BestOfNConfig

SCHEMA = {"strategy", "scene_type", "progress_mean", "progress_std", "accel_mean", "accel_std",
          "collision_rate", "consistency_mean", "scenes", "seeds"}


def test_study_writes_summary_table_csv_and_gif(tmp_path):
    scenes = [(four_way_scene("straight"), "straight"), (four_way_scene("right"), "right_turn")]
    cfg = StudyConfig(strategies=("topk", "hybrid", "hybrid+global", "hybrid+adaptive"), seeds=(0, 1),
                      bon=BestOfNConfig(n_warm=2, n_topk=2, k=8), num_replans=2, gif_scenes=1, gif_stride=30)
    summary = run_closed_loop_study(policy=ConstantVelocityPolicy(grid_vocab()), scenes=scenes,
                                    out_dir=tmp_path, cfg=cfg, log=lambda s: None)
    rows = summary["rows"]
    assert len(rows) == 8 and all(SCHEMA <= set(r) for r in rows)
    assert {(r["scenes"], r["seeds"]) for r in rows} == {(1, 2)}
    assert all(0.0 <= r["progress_mean"] <= 1.0 and r["accel_mean"] > 0 for r in rows)
    warm = {r["strategy"]: r["warm_chosen_share"] for r in rows}
    assert warm["topk"] == 0.0 and 0.0 <= warm["hybrid"] <= 1.0  # share of steps won by a Warm-K plan
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["rows"] == rows and on_disk["config"]["strategies"] == list(cfg.strategies)
    with open(tmp_path / "per_scene.csv") as f:
        assert len(list(csv.DictReader(f))) == 2 * 4 * 2  # scenes x strategies x seeds
    table = (tmp_path / "table.md").read_text()
    assert table.count("| straight (1 scenes x 2 seeds) |") == 4 and "Hybrid Warm-K/Top-K+adaptive" in table
    assert (tmp_path / "gifs" / "four_way_straight.gif").stat().st_size > 10_000
    paired = {(r["strategy"], r["scene_type"]): r for r in on_disk["paired"]}
    assert len(paired) == 6 and all(r["n"] == 2 for r in paired.values())  # 3 strategies x 2 types, 2 seeds
    by = {(r["strategy"], r["scene_type"]): r for r in rows}
    for (strategy, kind), r in paired.items():  # paired mean = difference of means when every episode pairs
        want = by[(strategy, kind)]["progress_mean"] - by[("topk", kind)]["progress_mean"]
        assert r["d_progress_mean"] == pytest.approx(want, abs=1e-9)
    assert "Paired against Top-K" in table and table.count("| straight | ") == 3
    assert json.loads((tmp_path / "scenes.json").read_text())["right_turn"] == ["four_way_right"]


def test_table_reports_change_against_top_k():
    rows = [{"strategy": "topk", "scene_type": "straight", "progress_mean": 0.5, "progress_std": 0.1,
             "accel_mean": 2.0, "accel_std": 0.5, "collision_rate": 0.25, "consistency_mean": 1.5,
             "scenes": 3, "seeds": 2},
            {"strategy": "hybrid", "scene_type": "straight", "progress_mean": 0.6, "progress_std": 0.05,
             "accel_mean": 1.0, "accel_std": 0.2, "collision_rate": 0.0, "consistency_mean": None,
             "scenes": 3, "seeds": 2, "offroad_rate": 0.125, "warm_chosen_share": 0.6}]
    table = markdown_table(rows)
    assert "| 50.0 ± 10.0 | 2.00 ± 0.50 | 25.0 | 1.50 |" in table
    assert "| +20.0% | -50.0% | 12.5 | 60.0 |" in table and "n/a" in table


def test_strategy_names():
    expected = ("hybrid", {"score": "global", "adaptive_t_warm": True})
    assert parse_strategy("hybrid+global+adaptive") == expected
    with pytest.raises(ConfigError, match="greedy"):
        parse_strategy("greedy")
    with pytest.raises(ConfigError, match="social"):
        StudyConfig(strategies=("topk+social",))


def test_cli_needs_scenes(capsys, tmp_path):
    rc = main(["plan", "--checkpoint", str(tmp_path / "x.pt"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "--data PATH and/or --synthetic N" in capsys.readouterr().err


def test_crop_keeps_agents_that_come_near_the_sdc():
    from grbo.plan.study import crop_agents

    scn = four_way_scene("straight")  # SDC, a crossing car (closest 22.3 m), a follower 15 m behind
    assert crop_agents(scn, 1.0).agents.object_id.tolist() == [[0]]
    assert crop_agents(scn, 16.0).agents.object_id.tolist() == [[0, 2]]
    assert crop_agents(scn, 25.0).agents.object_id.tolist() == [[0, 1, 2]]
    assert crop_agents(scn, 16.0).agents.is_sdc.tolist() == [[True, False]]


def test_cli_end_to_end_on_written_scenes(tmp_path, capsys):
    import torch

    from grbo.data.womd import write_scenarios
    from grbo.model.checkpoint import save_checkpoint
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy

    torch.manual_seed(0)
    vocab = grid_vocab()
    cfg = ModelConfig.preset("nano", vocab_size=vocab.size, use_goal=True, hidden_dim=16, num_heads=2,
                             head_dim=8, num_agent_layers=1, num_map_layers=1, num_freq_bands=4)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", SmartPolicy(cfg, vocab), vocab)
    data = tmp_path / "scenes.tfrecord"
    write_scenarios(data, [four_way_scene("straight"), four_way_scene("right"),
                           four_way_scene("straight", signalized=True, scenario_id="signal")])
    out = tmp_path / "out"
    rc = main(["plan", "--checkpoint", str(ckpt), "--data", str(data), "--strategy", "topk,hybrid",
               "--n-warm", "1", "--n-topk", "1", "--seeds", "0", "--gif", "0", "--out", str(out)])
    assert rc == 0 and "Hybrid Warm-K/Top-K" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    # the signalized copy is not an unprotected scene, so 2 scenes x 2 strategies
    assert sorted((r["strategy"], r["scene_type"]) for r in summary["rows"]) == [
        ("hybrid", "right_turn"), ("hybrid", "straight"), ("topk", "right_turn"), ("topk", "straight")]
    assert json.loads((out / "scenes.json").read_text())["straight"] == ["four_way_straight"]


def test_edge_tables_reach_the_candidate_rollouts():
    from grbo.plan.study import planner_for

    cfg = StudyConfig(edge_table_size=1024)
    assert planner_for(ConstantVelocityPolicy(grid_vocab()), "hybrid", cfg).source.engine.edge_table_size == 1024
    assert planner_for(ConstantVelocityPolicy(grid_vocab()), "topk", StudyConfig()).source.engine.edge_table_size == -1
    exact = StudyConfig(edge_table_size=0)
    assert planner_for(ConstantVelocityPolicy(grid_vocab()), "topk", exact).source.engine.edge_table_size == 0
    with pytest.raises(ConfigError, match="edge_table_size=1"):
        StudyConfig(edge_table_size=1)
