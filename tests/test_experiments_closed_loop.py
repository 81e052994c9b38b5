"""`grbo reproduce --profile closed-loop` end to end with a tiny goal-conditioned model."""

import dataclasses
import json

import pytest

from grbo.experiments.closed_loop import CLOSED_LOOP, reproduce_closed_loop
from grbo.experiments.profiles import PROFILES
from grbo.plan.study import StudyConfig
from grbo.sampling.best_of_n import BestOfNConfig

pytestmark = pytest.mark.slow


def test_closed_loop_profile_pretrains_a_goal_model_and_writes_the_summary(tmp_path):
    tiny = [o for o in PROFILES["smoke"].pretrain_overrides if o.startswith("model.")]
    prof = dataclasses.replace(CLOSED_LOOP, train_scenes=4, pretrain_overrides=("trainer.max_steps=3", *tiny))
    cfg = StudyConfig(seeds=(0,), bon=BestOfNConfig(n_warm=1, n_topk=1, k=4), num_replans=2, gif_scenes=0,
                      crop_radius=30.0)
    rec = reproduce_closed_loop(tmp_path, synthetic_per_type=1, study_cfg=cfg, profile=prof)
    summary = json.loads((tmp_path / "summary.json").read_text())
    rows = {(r["strategy"], r["scene_type"]) for r in summary["rows"]}
    assert {("topk", "straight"), ("hybrid", "straight"), ("topk", "right_turn"), ("hybrid", "right_turn")} <= rows
    assert rec["rows"] == len(summary["rows"])
    ckpt = json.loads((tmp_path / "stages" / "pretrain_goal.json").read_text())["checkpoint"]
    from grbo.model.checkpoint import load_policy

    assert load_policy(ckpt)[0].cfg.use_goal


def test_closed_loop_profile_post_trains_the_goal_model_and_plans_with_it(tmp_path):
    tiny = [o for o in PROFILES["smoke"].pretrain_overrides if o.startswith("model.")]
    prof = dataclasses.replace(CLOSED_LOOP, train_scenes=4, pretrain_overrides=("trainer.max_steps=2", *tiny))
    cfg = StudyConfig(seeds=(0,), bon=BestOfNConfig(n_warm=1, n_topk=1, k=4), num_replans=1, gif_scenes=0,
                      crop_radius=30.0, strategies=("hybrid",))
    rec = reproduce_closed_loop(tmp_path, synthetic_per_type=1, study_cfg=cfg, profile=prof, goal_posttrain="grbo",
                                posttrain_overrides=("data.subset=0.5", "max_iterations=1", "group_size=2"))
    assert rec["out"] == str(tmp_path / "study_grbo")
    assert not (tmp_path / "summary.json").exists()  # the default study's place stays free
    post = json.loads((tmp_path / "stages" / "posttrain_goal_grbo.json").read_text())
    summary = json.loads((tmp_path / "study_grbo" / "summary.json").read_text())
    assert summary["config"]["checkpoint"] == post["checkpoint"]

    from grbo.model.checkpoint import load_policy

    init = json.loads((tmp_path / "stages" / "pretrain_goal.json").read_text())["checkpoint"]
    a, b = load_policy(init)[0], load_policy(post["checkpoint"])[0]
    assert b.cfg.use_goal
    moved = max(float((p - q).detach().abs().max()) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert moved > 0  # one GRBO step changed the weights the planner uses
    from grbo.errors import ConfigError

    with pytest.raises(ConfigError, match="goal_posttrain='reinforce'"):
        reproduce_closed_loop(tmp_path, study_cfg=cfg, profile=prof, goal_posttrain="reinforce")
