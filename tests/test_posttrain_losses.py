"""Unit tests of the GRBO objective pieces (grbo.train.rl_losses) with hand-computed numbers."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.train.rl_losses import (
    categorical_entropy,
    clipped_ratio_objective,
    grbo_objective,
    group_advantages,
    k3_kl,
    nested_mean,
    reinforce_objective,
)


def test_advantages_are_group_mean_centred_without_std():
    # 2 scenes x G=2 rollouts, 2 agents; scene 0 agent 0 collides in rollout 0 only
    reward = torch.tensor([[-1.0, 0.0], [0.0, 0.0], [-1.0, -1.0], [-1.0, 0.0]])
    adv = group_advantages(reward, group_size=2)
    assert torch.equal(adv, torch.tensor([[-0.5, 0.0], [0.5, 0.0], [0.0, -0.5], [0.0, 0.5]]))
    # G=4, one agent collides in 1 of 4 rollouts: -0.75 / +0.25, NOT divided by std (0.433)
    adv4 = group_advantages(torch.tensor([[-1.0], [0.0], [0.0], [0.0]]), group_size=4)
    assert torch.allclose(adv4.squeeze(1), torch.tensor([-0.75, 0.25, 0.25, 0.25]))
    # the std-normalised ablation divides by the population std sqrt(3)/4
    adv4n = group_advantages(torch.tensor([[-1.0], [0.0], [0.0], [0.0]]), group_size=4, normalize_std=True)
    assert torch.allclose(adv4n.squeeze(1), torch.tensor([-0.75, 0.25, 0.25, 0.25]) / (math.sqrt(3) / 4), atol=1e-4)


def test_group_advantages_rejects_bad_rows():
    with pytest.raises(ValueError, match="group_size=3"):
        group_advantages(torch.zeros(4, 2), group_size=3)


def _clip(ratio: float, adv: float) -> tuple[float, bool]:
    logp = torch.tensor([math.log(ratio)])
    surr, r, clipped = clipped_ratio_objective(logp, torch.zeros(1), torch.tensor([adv]),
                                               torch.ones(1, dtype=torch.bool), eps_low=0.2, eps_high=0.4)
    assert abs(float(r) - ratio) < 1e-6
    return float(surr), bool(clipped)


def test_clipping_is_asymmetric():
    assert _clip(1.3, +1.0) == pytest.approx((1.3, False))  # inside 1 + eps_high = 1.4
    assert _clip(1.5, +1.0)[1] and _clip(1.5, +1.0)[0] == pytest.approx(1.4)
    assert _clip(0.7, -1.0)[1] and _clip(0.7, -1.0)[0] == pytest.approx(-0.8)  # below 1 - eps_low
    assert _clip(0.85, -1.0) == pytest.approx((-0.85, False))
    # pessimistic side is never clipped: large ratio with negative advantage keeps r * A
    assert _clip(1.5, -1.0) == pytest.approx((-1.5, False))
    assert _clip(0.7, +1.0) == pytest.approx((0.7, False))


def test_k3_averages_to_exact_kl_on_known_categorical_pair():
    p = torch.tensor([0.5, 0.3, 0.15, 0.05], dtype=torch.float64)
    q = torch.tensor([0.2, 0.4, 0.3, 0.1], dtype=torch.float64)
    exact = float((p * (p / q).log()).sum())  # KL(p || q) = 0.2448...
    gen = torch.Generator().manual_seed(0)
    n = 400_000
    idx = torch.multinomial(p, n, replacement=True, generator=gen)
    est = k3_kl(p.log()[idx], q.log()[idx])
    assert bool((est >= 0).all())
    # tolerance: 4 standard errors of the Monte Carlo mean (std of k3 here ~0.41 -> ~0.0026)
    tol = 4 * float(est.std()) / math.sqrt(n)
    assert abs(float(est.mean()) - exact) < tol, (float(est.mean()), exact, tol)
    assert tol < 0.005


def test_nested_mean_weights_agents_and_rollouts_equally():
    x = torch.tensor([[[1.0, 3.0], [10.0, 0.0]], [[4.0, 4.0], [0.0, 0.0]]])  # [R=2, A=2, T=2]
    mask = torch.tensor([[[True, True], [True, False]], [[True, True], [False, False]]])
    mean, n = nested_mean(x, mask)
    # rollout 0: agents (2, 10) -> 6; rollout 1: only agent 0 -> 4; mean 5
    assert float(mean) == pytest.approx(5.0) and int(n) == 2


def test_gradients_point_the_right_way_on_two_token_toy():
    theta = torch.zeros(2, requires_grad=True)  # logits of a 2-token policy, starts uniform
    opt = torch.optim.SGD([theta], lr=0.5)
    # 4 rollouts of one agent, one step: token 0 was sampled twice with A=+1, token 1 twice with A=-1
    tokens = torch.tensor([0, 0, 1, 1])
    adv = torch.tensor([[1.0], [1.0], [-1.0], [-1.0]])
    logp_ref = torch.log_softmax(torch.zeros(2), -1)[tokens].view(4, 1, 1)
    logp_old = logp_ref.clone()
    mask = torch.ones(4, 1, 1, dtype=torch.bool)
    for _ in range(3):
        logp = torch.log_softmax(theta, -1)[tokens].view(4, 1, 1)
        loss, _, stats = grbo_objective(logp, logp_old, logp_ref, adv, mask, beta=0.1)
        opt.zero_grad()
        loss.backward()
        assert theta.grad[0] < 0 < theta.grad[1]  # descending the loss raises token 0
        opt.step()
    assert float(torch.softmax(theta.detach(), -1)[0]) > 0.6
    assert stats.kl > 0 and stats.ratio_max > 1.0

    # once both ratios are outside the clip range (p0 = 0.75: r = 1.5 and 0.5) the surrogate stops pushing
    theta1 = torch.tensor([math.log(3.0), 0.0], requires_grad=True)
    logp = torch.log_softmax(theta1, -1)[tokens].view(4, 1, 1)
    loss, _, stats = grbo_objective(logp, logp_old, logp_ref, adv, mask, beta=0.0)
    loss.backward()
    assert stats.clip_frac == 1.0 and float(theta1.grad.abs().max()) == 0.0

    # with zero advantage only the KL acts: a policy off the reference is pulled back towards it
    theta2 = torch.tensor([1.0, 0.0], requires_grad=True)
    logp = torch.log_softmax(theta2, -1)[tokens].view(4, 1, 1)
    loss, _, _ = grbo_objective(logp, logp.detach(), logp_ref, torch.zeros(4, 1), mask, beta=1.0)
    loss.backward()
    assert theta2.grad[0] > 0 > theta2.grad[1]


def test_first_epoch_ratio_is_one_and_reinforce_sign():
    logp = torch.log(torch.tensor([[[0.2, 0.5]]]))
    mask = torch.ones_like(logp, dtype=torch.bool)
    loss, n, stats = grbo_objective(logp, logp.clone(), logp.clone(), torch.tensor([[0.5]]), mask)
    assert stats.ratio_mean == pytest.approx(1.0) and stats.clip_frac == 0.0 and stats.kl == pytest.approx(0.0)
    assert float(loss) == pytest.approx(-0.5) and int(n) == 1
    lp = logp.clone().requires_grad_(True)
    rloss, _, _ = reinforce_objective(lp, torch.tensor([[-1.0]]), mask)
    rloss.backward()
    assert bool((lp.grad > 0).all())  # a penalised rollout's tokens are pushed down


def test_categorical_entropy_uniform_is_log_k():
    assert float(categorical_entropy(torch.zeros(7))) == pytest.approx(math.log(7))
