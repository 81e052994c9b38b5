"""Pure loss functions of RL post-training: group advantages, the clipped ratio objective, the k3
KL estimator and the full GRBO objective (method.md, section 4).

Shape letters: ``B`` scenes, ``G`` rollouts per scene (rows ``b*G .. b*G+G-1`` are scene ``b``),
``A`` agents, ``T`` token steps (16 generated tokens). Log-probabilities are natural logs of the
probability of the *sampled* token, one value per (rollout, agent, token step).

GRBO differs from GRPO in three ways, all visible below: rewards and advantages are per agent
(each agent is compared with itself across the G rollouts of its scene), the advantage is not
divided by the group std (that would up-weight scenes where everyone almost always or almost
never collides - the "scenario difficulty bias"), and the ratio clip is asymmetric
("clip-higher": ``eps_high > eps_low`` lets rare good tokens grow faster than bad ones shrink).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# log(pi_ref / pi) is clamped to this range before exponentiating in k3: a token the reference
# finds e^-20 times less likely than the policy already costs ~19 nats; beyond that the estimator
# only adds overflow risk, not signal.
_K3_LOG_RATIO_CLAMP = 20.0


def group_advantages(reward: Tensor, group_size: int, normalize_std: bool = False,
                     eps: float = 1e-6) -> Tensor:
    """Group-relative advantage per agent: ``A^j_i = R^j_i - mean_j' R^j'_i``.

    reward [B*G, A] (rows b*G .. b*G+G-1 are the G rollouts of scene b) -> advantages [B*G, A].
    With ``normalize_std`` (an ablation, not GRBO) the centred reward is divided by the
    per-agent std over the group (population std) plus ``eps``.
    """
    if reward.dim() != 2:
        raise ValueError(f"group_advantages: reward must be [B*G, A], got shape {tuple(reward.shape)}")
    if group_size < 1 or reward.shape[0] % group_size:
        raise ValueError(f"group_advantages: {reward.shape[0]} rows are not a multiple of "
                         f"group_size={group_size}")
    r = reward.reshape(-1, group_size, reward.shape[1])  # [B, G, A]
    adv = r - r.mean(1, keepdim=True)
    if normalize_std:
        adv = adv / (r.std(1, unbiased=False, keepdim=True) + eps)
    return adv.reshape_as(reward)


def clipped_ratio_objective(logp: Tensor, logp_old: Tensor, adv: Tensor, mask: Tensor,
                            eps_low: float, eps_high: float) -> tuple[Tensor, Tensor, Tensor]:
    """Per-token PPO-style surrogate ``min(r A, clip(r, 1 - eps_low, 1 + eps_high) A)``.

    logp, logp_old [..., T] (policy being trained / policy that sampled), adv broadcastable to
    them (e.g. [B*G, A, 1] for an advantage shared by all token steps), mask [..., T] bool.
    Returns (surrogate [..., T] (0 where masked), ratio [..., T], clipped [..., T] bool): a token
    counts as clipped when the clipped branch is the active one and carries no gradient, i.e.
    ``r > 1 + eps_high`` with A > 0 or ``r < 1 - eps_low`` with A < 0.
    """
    if eps_low < 0 or eps_high < 0:
        raise ValueError(f"clip epsilons must be >= 0, got eps_low={eps_low}, eps_high={eps_high}")
    ratio = torch.exp(logp - logp_old)
    adv = torch.broadcast_to(adv, ratio.shape)
    unclipped = ratio * adv
    clipped_term = ratio.clamp(1.0 - eps_low, 1.0 + eps_high) * adv
    surrogate = torch.minimum(unclipped, clipped_term)
    clipped = ((ratio > 1.0 + eps_high) & (adv > 0)) | ((ratio < 1.0 - eps_low) & (adv < 0))
    surrogate = torch.where(mask, surrogate, torch.zeros_like(surrogate))
    return surrogate, ratio, clipped & mask


def k3_kl(logp: Tensor, logp_ref: Tensor) -> Tensor:
    """Unbiased, non-negative "k3" estimate of KL(pi || pi_ref) from one sampled token.

    ``pi_ref/pi - log(pi_ref/pi) - 1`` per token; logp, logp_ref [...] -> [...] (>= 0).
    Its expectation over tokens drawn from pi is exactly KL(pi || pi_ref).
    """
    log_ratio = (logp_ref - logp).clamp(-_K3_LOG_RATIO_CLAMP, _K3_LOG_RATIO_CLAMP)
    return torch.exp(log_ratio) - log_ratio - 1.0


def nested_mean(x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """``mean_j mean_i mean_t`` of x over valid tokens, as method.md writes the objective.

    x, mask [R, A, T] (R rollouts). Each agent is averaged over its valid steps, each rollout over
    its agents with at least one valid step, then rollouts are averaged over those with at least
    one such agent. Returns (scalar mean, number of rollouts that counted) so that gradient
    accumulation can weight micro-batches by rollout count.
    """
    m = mask.to(x.dtype)
    n_t = m.sum(-1)  # [R, A]
    per_agent = (x * m).sum(-1) / n_t.clamp(min=1)
    agent_ok = (n_t > 0).to(x.dtype)
    n_a = agent_ok.sum(-1)  # [R]
    per_rollout = (per_agent * agent_ok).sum(-1) / n_a.clamp(min=1)
    roll_ok = (n_a > 0).to(x.dtype)
    n_r = roll_ok.sum()
    return (per_rollout * roll_ok).sum() / n_r.clamp(min=1), n_r


@dataclass(frozen=True)
class ObjectiveStats:
    """Diagnostics of one objective evaluation (all detached Python floats)."""

    objective: float  # J (to maximise)
    surrogate: float  # the clipped-ratio part of J
    kl: float  # mean k3 KL to the reference (nested mean, like J)
    clip_frac: float  # share of valid tokens whose clipped branch is active
    ratio_mean: float
    ratio_max: float
    entropy: float  # mean token entropy in nats (nan if not given)
    tokens: int  # valid tokens

    def as_dict(self, prefix: str = "train/") -> dict[str, float]:
        return {f"{prefix}{k}": float(v) for k, v in self.__dict__.items()}


def grbo_objective(logp: Tensor, logp_old: Tensor, logp_ref: Tensor, adv: Tensor, mask: Tensor, *,
                   eps_low: float = 0.2, eps_high: float = 0.4, beta: float = 0.1,
                   entropy: Tensor | None = None) -> tuple[Tensor, Tensor, ObjectiveStats]:
    """The GRBO loss ``-J`` with ``J = mean_j mean_i mean_t [min(r A, clip(r) A) - beta D_KL]``.

    logp [R, A, T] (with grad, current policy pi_phi), logp_old [R, A, T] (pi_old, detached),
    logp_ref [R, A, T] (frozen reference, detached), adv [R, A] (the same value for every token
    step of an agent), mask [R, A, T] bool (valid sampled tokens), entropy [R, A, T] optional
    (nats, current policy, for logging only). The KL uses the k3 estimator on the sampled
    tokens. Returns (loss scalar, rollouts counted (for accumulation weights), stats).
    """
    if not (logp.shape == logp_old.shape == logp_ref.shape == mask.shape):
        raise ValueError(f"grbo_objective: shapes differ: logp {tuple(logp.shape)}, logp_old "
                         f"{tuple(logp_old.shape)}, logp_ref {tuple(logp_ref.shape)}, "
                         f"mask {tuple(mask.shape)}")
    surrogate, ratio, clipped = clipped_ratio_objective(logp, logp_old.detach(), adv.unsqueeze(-1), mask,
                                                        eps_low, eps_high)
    kl = k3_kl(logp, logp_ref.detach())
    per_token = surrogate - beta * kl
    objective, n_rollouts = nested_mean(per_token, mask)
    with torch.no_grad():
        surr_mean, _ = nested_mean(surrogate, mask)
        kl_mean, _ = nested_mean(kl, mask)
        stats = _stats(objective, surr_mean, kl_mean, ratio, clipped, mask, entropy)
    return -objective, n_rollouts, stats


def _stats(objective: Tensor, surr: Tensor, kl: Tensor, ratio: Tensor, clipped: Tensor, mask: Tensor,
           entropy: Tensor | None) -> ObjectiveStats:
    n = int(mask.sum())
    denom = max(n, 1)
    valid_ratio = ratio[mask]
    ent = float("nan") if entropy is None else float(entropy[mask].sum()) / denom
    return ObjectiveStats(
        objective=float(objective), surrogate=float(surr), kl=float(kl),
        clip_frac=float(clipped.sum()) / denom,
        ratio_mean=float(valid_ratio.mean()) if n else 1.0,
        ratio_max=float(valid_ratio.max()) if n else 1.0,
        entropy=ent, tokens=n)


def reinforce_objective(logp: Tensor, reward: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, float]:
    """Plain REINFORCE: ``J = mean_j mean_i mean_t [R^j_i log pi(a^j_i,t)]``, no baseline, no clip.

    logp [R, A, T] (with grad), reward [R, A], mask [R, A, T]. Returns (loss = -J, rollouts
    counted, mean log-prob of the valid sampled tokens).
    """
    objective, n_rollouts = nested_mean(logp * reward.unsqueeze(-1), mask)
    with torch.no_grad():
        mean_logp = float(logp[mask].mean()) if bool(mask.any()) else 0.0
    return -objective, n_rollouts, mean_logp


def categorical_entropy(logits: Tensor) -> Tensor:
    """Entropy in nats of softmax(logits) over the last axis. logits [..., K] -> [...]."""
    logp = torch.log_softmax(logits.float(), -1)
    return -(logp.exp() * logp).sum(-1)
