"""Receding-horizon closed loop (grbo.plan.planner) with the real rollout engine and test doubles."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from _plan_helpers import ConstantVelocityPolicy

from grbo.model.config import ModelConfig
from grbo.model.policy import SmartPolicy
from grbo.plan.cost import SimStepCost, episode_metrics
from grbo.plan.fixtures import four_way_scene, grid_vocab
from grbo.plan.planner import Candidates, ClosedLoopPlanner, PlannerConfig, scene_at
from grbo.plan.source import EngineSource
from grbo.sampling.best_of_n import BestOfNConfig


class RecordingSource:
    """Random straight-line candidates; records every call."""

    def __init__(self):
        self.calls = []

    def __call__(self, scn, n, *, warm, warm_rows, gen):
        a = scn.agents
        self.calls.append({"n": n, "warm": warm, "warm_rows": warm_rows, "x0": a.xy[0, 0, 10].clone()})
        num = a.xy.shape[1]
        speed = 4 + 4 * torch.rand(n, num, 1, generator=gen)
        dist = speed * 0.1 * torch.arange(1, 81)
        h = a.heading[0, :, 10][None, :, None].expand(n, num, 80)
        xy = a.xy[0, :, 10][None, :, None] + dist[..., None] * torch.stack([h.cos(), h.sin()], -1)
        traj = torch.cat([xy, h[..., None]], -1)
        return Candidates(traj, traj[:, :, 4::5], a.sim_mask[0][None].expand(n, num))


def test_one_action_per_replanning_step_and_stop_at_80_steps():
    scn = four_way_scene("straight")
    src = RecordingSource()
    res = ClosedLoopPlanner(src, SimStepCost(), PlannerConfig(strategy="hybrid")).run(scn, seed=0)
    assert (res.actions, res.steps, len(src.calls), res.plans.shape) == (16, 80, 16, (16, 80, 3))
    assert all(c["n"] == 16 and c["warm_rows"] == 8 for c in src.calls)
    assert src.calls[0]["warm"] is None and all(c["warm"] is not None for c in src.calls[1:])
    assert bool(res.valid[:, :91].all()) and res.xyz.shape == (3, 91, 3)
    for r in range(16):
        c = 10 + 5 * r
        # the re-timed scene of step r starts where the ego was after r actions
        assert torch.allclose(src.calls[r]["x0"], res.xyz[0, c, :2])
        # exactly the first token (5 steps) of the chosen plan was executed, nothing more
        assert torch.allclose(res.xyz[0, c + 1 : c + 6, :2], res.plans[r, :5, :2])
        if r < 15:
            assert not torch.allclose(res.xyz[0, c + 6, :2], res.plans[r, 5, :2])
            # the warm start of step r + 1 is plan r shifted by one token
            warm = src.calls[r + 1]["warm"]
            assert torch.allclose(warm.target[:15, :2], res.plans[r, 9::5, :2])
            assert warm.target_valid.tolist() == [True] * 15 + [False] and warm.t_warm == 2


def test_log_replay_keeps_the_others_on_their_log():
    scn = four_way_scene("straight")
    cfg = PlannerConfig(strategy="topk", others="log", bon=BestOfNConfig(n_warm=2, n_topk=2))
    res = ClosedLoopPlanner(RecordingSource(), SimStepCost(), cfg).run(scn, seed=1)
    assert torch.equal(res.xyz[1:], scn.agents.xyz[0, 1:])
    assert not torch.allclose(res.xyz[0, 11:], scn.agents.xyz[0, 0, 11:])


def test_scene_at_retimes_history_and_future():
    scn = four_way_scene("right")
    now = scene_at(scn, 30)
    a, b = now.agents, scn.agents
    assert torch.equal(a.xyz[0, :, :71], b.xyz[0, :, 20:])  # new index i = old 20 + i
    assert not bool(a.valid[0, :, 71:].any()) and float(a.xyz[0, :, 71:].abs().sum()) == 0.0
    assert now.extras["time_offset"] == 20


def _consistency(strategy: str, seed: int) -> float:
    pol = ConstantVelocityPolicy(grid_vocab())
    cfg = PlannerConfig(strategy=strategy, bon=BestOfNConfig(n_warm=2, n_topk=2, k=8, t_warm=2))
    scn = four_way_scene("straight")
    res = ClosedLoopPlanner(EngineSource(pol, k=8), SimStepCost(), cfg).run(scn, seed=seed)
    assert res.steps == 80
    m = episode_metrics(scn, res, strategy=strategy, scene_type="straight", seed=seed)
    # steps 1..15 have a warm start; Warm-K draws only Warm-K plans, Top-K none
    assert m.warm_chosen == {"warmk": 1.0, "topk": 0.0}[strategy]
    return m.consistency


def test_warm_k_plans_are_more_consistent_than_top_k_on_fixed_seeds():
    # rollout engine + warm_k sampler + a constant-velocity policy whose top-K samples jitter
    top = [_consistency("topk", s) for s in range(3)]
    warm = [_consistency("warmk", s) for s in range(3)]
    # measured: top-K 3.19 / 3.61 / 3.92 m, Warm-K 2.81 / 2.34 / 2.79 m (mean -24%)
    assert sum(warm) <= 0.85 * sum(top), (top, warm)
    assert all(w < t for w, t in zip(warm, top))


def test_smart_policy_end_to_end_with_cached_map():
    torch.manual_seed(0)
    vocab = grid_vocab()
    cfg = ModelConfig.preset("nano", vocab_size=vocab.size, use_goal=True, hidden_dim=32, num_agent_layers=1,
                             num_map_layers=1, num_freq_bands=8)
    pol = SmartPolicy(cfg, vocab).eval()
    scn = four_way_scene("right")
    pcfg = PlannerConfig(strategy="hybrid", num_replans=2, bon=BestOfNConfig(n_warm=2, n_topk=2))
    res = ClosedLoopPlanner(EngineSource(pol, k=4), SimStepCost(), pcfg).run(scn, seed=0)
    assert (res.actions, res.steps) == (2, 10) and res.chosen.shape == (2,)
    # the reused map encoding equals a fresh one in the moved working frame
    src = EngineSource(pol, k=4)
    src(scn, 1, warm=None, warm_rows=0, gen=torch.Generator().manual_seed(0))
    later = scene_at(scn, 40)
    inp = pol.prepare(later)
    cached, fresh = src.map_encoding(later, inp), pol.encode_map(inp)
    assert torch.allclose(cached.feat, fresh.feat, atol=1e-5) and torch.allclose(cached.pose, fresh.pose)
    assert all(torch.allclose(x[0], y[0], atol=1e-5) for x, y in zip(cached.kv, fresh.kv))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a = src(later, 2, warm=None, warm_rows=0, gen=g1)
    b = EngineSource(pol, k=4, cache_map=False)(later, 2, warm=None, warm_rows=0, gen=g2)
    assert torch.allclose(a.traj, b.traj, atol=1e-4)


def test_policy_mode_drops_agents_not_valid_now():
    scn = four_way_scene("straight")
    a = scn.agents
    valid = a.valid.clone()
    valid[0, 2, :11] = False  # the follower appears only later in the log
    scn = dataclasses.replace(scn, agents=dataclasses.replace(a, valid=valid))
    res = ClosedLoopPlanner(RecordingSource(), SimStepCost(), PlannerConfig(strategy="topk")).run(scn)
    assert not bool(res.valid[2].any()) and bool(res.valid[1].all())


@pytest.mark.parametrize("bad", [{"strategy": "greedy"}, {"others": "replay"}, {"num_replans": 17}])
def test_bad_planner_config(bad):
    from grbo.errors import ConfigError
    with pytest.raises(ConfigError):
        PlannerConfig(**bad)
