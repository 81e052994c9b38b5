"""GRBO learns: on a few dense interactive synthetic scenes, a quickly pre-trained small model
post-trained with GRBO for a bounded number of iterations collides at least 20% less (relative)
in fixed-seed evaluation rollouts, while the KL to the reference stays small.

The outcome depends on float rounding (another CPU or thread count trains another model from the
same seeds). Measured on 9 initialisation seeds (``tiny_policy(seed=0..8)``, a Zen 1 EPYC): -40% to
-80%, median -62%; CI's machine gave -28% for seed 0. The bound sits well below that spread.

Slow (a few minutes on one CPU core): ``pytest -m slow tests/test_posttrain_learning.py``.
"""

from __future__ import annotations

import pytest
import torch
from _posttrain_helpers import pretrain, small_config, synthetic_scenes, tiny_policy

from grbo.data.scenario import collate
from grbo.model.checkpoint import load_policy
from grbo.sim.rollout import RolloutEngine
from grbo.train.posttrain import posttrain
from grbo.train.posttrain_config import RewardConfig
from grbo.train.rewards import compute_rewards
from grbo.train.rl_losses import k3_kl
from grbo.train.rollout_batch import future_inputs, rollout_valid_10hz, score_tokens

EVAL_ROLLOUTS = 16  # per scene, fixed generator seed
TOP_K = 8
MIN_RELATIVE_DROP = 0.2  # collision rate after <= (1 - this) x before
KL_BOUND = 0.25  # nats per sampled token (k3 estimate against the pre-trained reference)


def evaluate(policy, scenes, ref=None) -> tuple[float, float]:
    """(collision rate over all simulated agents and rollouts, mean k3 KL to ``ref`` per token)."""
    scn = collate(scenes)
    g = EVAL_ROLLOUTS
    ro = RolloutEngine().rollout(policy.eval(), scn, "top_k", g, gen=torch.Generator().manual_seed(123), k=TOP_K)
    terms = compute_rewards(ro.traj, rollout_valid_10hz(ro.token_valid), ro.scn, RewardConfig(), g)
    rate = float(terms.collided.sum() / terms.mask.sum())
    kl = float("nan")
    if ref is not None:
        with torch.no_grad():
            scored, _ = score_tokens(ref.eval(), ro.inputs, future_inputs(ro), ro.tokens, g)
        kl = float(k3_kl(ro.logp, scored.logp)[ro.token_valid].mean())
    return rate, kl


@pytest.mark.slow
def test_grbo_lowers_the_rollout_collision_rate(tmp_path):
    scenes = synthetic_scenes(4, seed=5, max_agents=10)
    policy, vocab = tiny_policy(scenes)
    losses = pretrain(policy, scenes, steps=60)
    assert losses[-1] < 0.5 * losses[0]  # the imitation model did learn something
    before, _ = evaluate(policy, scenes)
    assert before > 0.1  # dense, interactive: the imitation model collides often

    # paper defaults (G = 8, beta = 0.1, eps 0.2 / 0.4, no std normalisation); 3 PPO epochs per batch
    # of rollouts and lr 2e-3 so that 16 iterations suffice on a CPU; all parameters trainable
    cfg = small_config(group_size=8, top_k=TOP_K, effective_batch=4, micro_batch=2, epochs=16, ppo_epochs=3,
                       lr=2e-3, beta=0.1, grad_clip=1.0, freeze=())
    result = posttrain(cfg, (policy, vocab), tmp_path / "grbo", scenes=scenes, progress=False)
    post, _, _ = load_policy(result.checkpoint)
    after, kl = evaluate(post, scenes, ref=policy)
    print(f"collision rate {before:.3f} -> {after:.3f} ({after / before - 1:+.1%} relative), KL {kl:.4f}")
    assert after <= (1.0 - MIN_RELATIVE_DROP) * before
    assert 0.0 < kl < KL_BOUND
