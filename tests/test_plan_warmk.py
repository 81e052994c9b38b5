"""Warm-K sampler (grbo.sampling.warm_k) at the level of one decoding step."""

from __future__ import annotations

import pytest
import torch

from grbo.errors import ConfigError
from grbo.sampling.base import SAMPLERS, StepContext, get_sampler
from grbo.sampling.top_k import argmax, top_k
from grbo.sampling.warm_k import warm_k

N, K = 64, 40


def _ctx(step: int, target_valid: torch.Tensor | None = None) -> StepContext:
    """Token i moves i * 0.25 m forward from the origin; the target lies 5.1 m ahead (no ties)."""
    def end_pose(ids: torch.Tensor) -> torch.Tensor:
        x = ids.float() * 0.25
        return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)

    target = torch.tensor([[5.1, 0.0, 0.0]]).expand(N, 3)
    return StepContext(step=step, pose=torch.zeros(N, 3), ttype=torch.zeros(N, dtype=torch.long),
                       box=torch.tensor([[4.8, 2.0]]).expand(N, 2), active=torch.ones(N, dtype=torch.bool),
                       target=target, target_valid=target_valid, end_pose_fn=end_pose)


def _logits(seed: int = 0) -> torch.Tensor:
    return torch.randn(N, K, generator=torch.Generator().manual_seed(seed)) * 2


def test_registered_under_warm_k():
    assert get_sampler("warm_k") is warm_k and SAMPLERS["warm_k"] is warm_k


def test_k1_is_greedy_on_warm_and_free_steps():
    logits = _logits()
    for step in (0, 1, 5):
        ids = warm_k(logits, _ctx(step), torch.Generator().manual_seed(3), k=1, t_warm=2)
        assert torch.equal(ids, argmax(logits))


def test_t_warm_0_equals_top_k_with_the_same_seed():
    logits = _logits(1)
    for step in (0, 1, 7):
        a = warm_k(logits, _ctx(step), torch.Generator().manual_seed(11), k=8, t_warm=0)
        b = top_k(logits, _ctx(step), torch.Generator().manual_seed(11), k=8)
        assert torch.equal(a, b)
    # and the draw is really random: another seed changes some rows
    c = warm_k(logits, _ctx(0), torch.Generator().manual_seed(12), k=8, t_warm=0)
    assert (c != a).sum() >= 10


def test_warm_steps_take_the_top_k_token_nearest_the_previous_plan():
    logits = _logits(2)
    k = 8
    top = logits.topk(k, -1).indices
    expected = top.gather(-1, (top.float() * 0.25 - 5.1).abs().argmin(-1, keepdim=True)).squeeze(-1)
    valid = torch.arange(N) % 2 == 0  # odd rows (other agents) have no target
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    ids = warm_k(logits, _ctx(1, valid), g1, k=k, t_warm=2)
    free = top_k(logits, _ctx(1), g2, k=k)
    assert torch.equal(ids[valid], expected[valid])
    assert torch.equal(ids[~valid], free[~valid])  # same RNG use as top-k
    # the chosen token is never outside the top k
    assert bool((ids[:, None] == top).any(-1).all())
    # after the warm steps: plain top-k again
    assert torch.equal(warm_k(logits, _ctx(2, valid), torch.Generator().manual_seed(5), k=k, t_warm=2),
                       top_k(logits, _ctx(2), torch.Generator().manual_seed(5), k=k))


def test_bad_options():
    with pytest.raises(ConfigError, match="t_warm"):
        warm_k(_logits(), _ctx(0), None, t_warm=-1)
    with pytest.raises(ConfigError, match="k=0"):
        warm_k(_logits(), _ctx(0), None, k=0)


def test_engine_rollouts_k1_greedy_and_t_warm_0_top_k():
    """The same properties through the rollout engine (16 token steps, 3 agents, 4 rollouts)."""
    from _plan_helpers import ConstantVelocityPolicy

    from grbo.plan.fixtures import four_way_scene, grid_vocab
    from grbo.sim.rollout import RolloutEngine

    pol = ConstantVelocityPolicy(grid_vocab())
    scn = four_way_scene("straight")
    eng = RolloutEngine()
    plan = eng.rollout(pol, scn, "top_k", 4, gen=torch.Generator().manual_seed(0), k=8)
    target, valid = plan.pose, torch.ones(plan.pose.shape[:-1], dtype=torch.bool)

    def run(name, seed, **kw):
        return eng.rollout(pol, scn, name, 4, gen=torch.Generator().manual_seed(seed), **kw).tokens

    greedy = run("argmax", 0)
    assert torch.equal(run("warm_k", 1, k=1, t_warm=2, target=target, target_valid=valid), greedy)
    no_warm = run("warm_k", 7, k=8, t_warm=0, target=target, target_valid=valid)
    assert torch.equal(no_warm, run("top_k", 7, k=8))
    # with the warm steps on, the first two steps follow the earlier rollouts' poses more closely
    warm = eng.rollout(pol, scn, "warm_k", 4, gen=torch.Generator().manual_seed(7), k=8, t_warm=2,
                       target=target, target_valid=valid)
    free = eng.rollout(pol, scn, "top_k", 4, gen=torch.Generator().manual_seed(7), k=8)
    d_warm = (warm.pose[:, :, :2, :2] - target[:, :, :2, :2]).norm(dim=-1).mean()
    d_free = (free.pose[:, :, :2, :2] - target[:, :, :2, :2]).norm(dim=-1).mean()
    assert float(d_warm) < 0.5 * float(d_free)
