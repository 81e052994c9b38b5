"""Closed-loop metrics and the Best-of-N scores on hand-made cases."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.errors import ConfigError
from grbo.metrics.closed_loop import (
    SceneMetrics,
    aggregate,
    mean_abs_accel,
    paired_differences,
    plan_consistency,
    progress_ratio,
    route_arclength,
)
from grbo.sampling.best_of_n import BestOfNConfig, adaptive_t_warm, ego_score, global_score


def test_progress_along_an_l_shaped_route():
    route = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]])  # 20 m, right turn
    pts = torch.tensor([[5.0, 1.0], [10.5, -4.0], [12.0, -12.0], [-3.0, 0.0]])
    assert torch.allclose(route_arclength(pts, route), torch.tensor([5.0, 14.0, 20.0, 0.0]))
    assert float(progress_ratio(torch.tensor([10.5, -4.0]), route)) == pytest.approx(0.7)
    # padded route points are ignored
    padded = torch.cat([route, torch.tensor([[99.0, 99.0]])])
    valid = torch.tensor([True, True, True, False])
    assert float(progress_ratio(torch.tensor([10.5, -4.0]), padded, valid)) == pytest.approx(0.7)


def test_mean_abs_accel_of_a_braking_then_cruising_track():
    # 10 Hz: speeds 10, 9, 8 (braking at 10 m/s^2), then 8, 8
    x = torch.tensor([0.0, 1.0, 1.9, 2.7, 3.5, 4.3])
    xy = torch.stack([x, torch.zeros_like(x)], -1)
    # accelerations -10, -10, 0, 0 -> mean |a| = 5
    assert float(mean_abs_accel(xy)) == pytest.approx(5.0, rel=1e-5)


def test_plan_consistency_measures_the_overlap_only():
    h = 80
    t = torch.arange(h, dtype=torch.float32)
    plan0 = torch.stack([t, torch.zeros(h)], -1)  # 1 m per step along x, from step 1
    plan1 = torch.stack([t + 5, torch.full((h,), 0.5)], -1)  # the same path, shifted laterally 0.5 m
    plan2 = torch.stack([t + 10, torch.full((h,), 0.5)], -1)  # continues plan1 exactly
    d = plan_consistency(torch.stack([plan0, plan1, plan2]), shift=5)
    assert float(d) == pytest.approx(0.25)  # (0.5 + 0.0) / 2
    nan = plan_consistency(torch.stack([plan0, plan1]), valid=torch.tensor([True, False]))
    assert math.isnan(float(nan))


def test_ego_score_hand_made_case():
    # 2 candidates, T = 4 steps. Candidate 0 collides at 1 step with |a| = 1 everywhere;
    # candidate 1 never collides, |a| = 3 everywhere.
    collision = torch.tensor([[False, True, False, False], [False, False, False, False]])
    accel = torch.tensor([[1.0, -1.0, 1.0, -1.0], [3.0, 3.0, -3.0, -3.0]])
    s = ego_score(collision, accel, w_collision=10.0, w_accel=1.0)
    # S0 = -(10 + 4) / 4 = -3.5; S1 = -12 / 4 = -3
    assert torch.allclose(s, torch.tensor([-3.5, -3.0]))
    s = ego_score(collision, accel, w_collision=2.0, w_accel=1.0)
    assert torch.allclose(s, torch.tensor([-1.5, -3.0]))
    first_two = torch.tensor([[True, True, False, False]] * 2)
    s = ego_score(collision, accel, first_two, w_collision=10.0, w_accel=1.0)
    assert torch.allclose(s, torch.tensor([-6.0, -3.0]))  # first two steps: (1 + 10 + 1) / 2


def test_global_score_adds_the_mean_of_the_others():
    collision = torch.zeros(1, 3, 2, dtype=torch.bool)
    collision[0, 2] = True  # agent 2 collides at both steps
    accel = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [0.0, 0.0]]])
    valid = torch.ones(1, 3, 2, dtype=torch.bool)
    s = global_score(collision, accel, valid, 0, w_collision=10.0, w_accel=1.0, w_others=0.5)
    # ego -1; others: agent 1 -2, agent 2 -10 -> mean -6; total -1 + 0.5 * -6 = -4
    assert torch.allclose(s, torch.tensor([-4.0]))


def test_adaptive_t_warm_from_agreement():
    cfg = BestOfNConfig(adaptive_t_warm=True, t_warm_max=4, agree_lo=0.5, agree_hi=2.0)
    prev = torch.zeros(16, 2)
    pv = torch.ones(16, dtype=torch.bool)
    near = torch.zeros(2, 16, 2)
    near[1] += 5.0
    assert adaptive_t_warm(near, prev, pv, cfg) == 4  # candidate 0 agrees exactly
    mid = torch.zeros(1, 16, 2)
    mid[..., 0] = 1.25  # halfway between lo and hi
    assert adaptive_t_warm(mid, prev, pv, cfg) == 2
    assert adaptive_t_warm(near + 5.0, prev, pv, cfg) == 0
    assert adaptive_t_warm(near, prev, torch.zeros(16, dtype=torch.bool), cfg) == 0


def test_bad_best_of_n_config():
    with pytest.raises(ConfigError, match="n_warm"):
        BestOfNConfig(n_warm=0, n_topk=0)
    with pytest.raises(ConfigError, match="score"):
        BestOfNConfig(score="social")  # type: ignore[arg-type]


def test_aggregate_mean_std_over_scenes_and_seeds():
    rows = [SceneMetrics("a", "straight", "topk", s, p, acc, col, False, 1.0, 0.1)
            for s, p, acc, col in [(0, 0.5, 1.0, True), (1, 0.7, 2.0, False)]]
    rows.append(SceneMetrics("b", "straight", "hybrid", 0, 0.9, 0.5, False, False, 0.2, 0.1))
    out = {r["strategy"]: r for r in aggregate(rows)}
    assert out["topk"]["progress_mean"] == pytest.approx(0.6)
    assert out["topk"]["progress_std"] == pytest.approx(0.1)
    assert out["topk"]["accel_std"] == pytest.approx(0.5)
    assert out["topk"]["collision_rate"] == pytest.approx(0.5)
    assert (out["topk"]["scenes"], out["topk"]["seeds"], out["hybrid"]["progress_std"]) == (1, 2, 0.0)


def test_paired_differences_match_episodes_by_scene_and_seed():
    def row(sid, strategy, seed, progress, accel, collision=False, kind="straight"):
        return SceneMetrics(sid, kind, strategy, seed, progress, accel, collision, False, 1.0, 0.1)

    rows = [row("a", "topk", 0, 0.2, 1.0, True), row("a", "hybrid", 0, 0.5, 0.8),
            row("b", "topk", 0, 0.9, 1.2), row("b", "hybrid", 0, 0.8, 1.0),
            row("c", "topk", 0, 0.4, 1.0), row("c", "hybrid", 0, 0.4, 1.3),
            row("d", "hybrid", 0, 1.0, 0.1),  # no Top-K episode: not paired
            row("e", "topk", 0, 0.1, 1.0, kind="right_turn")]
    (out,) = paired_differences(rows)
    assert (out["strategy"], out["scene_type"], out["n"]) == ("hybrid", "straight", 3)
    assert out["d_progress_mean"] == pytest.approx((0.3 - 0.1 + 0.0) / 3)
    d = torch.tensor([0.3, -0.1, 0.0], dtype=torch.float64)
    assert out["d_progress_se"] == pytest.approx(float(d.std() / math.sqrt(3)))
    assert out["d_accel_mean"] == pytest.approx((-0.2 - 0.2 + 0.3) / 3)
    assert out["d_collision_mean"] == pytest.approx(-1 / 3)
    assert out["progress_wins"] == pytest.approx((1 + 0 + 0.5) / 3)
