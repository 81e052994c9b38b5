"""GRBO - Group Relative Behavior Optimization (method.md, section 4, exactly).

Per iteration and scene: G complete multi-agent rollouts with ``pi_old`` (top-k sampling, the
shared engine), the binary collision-only reward per agent ``R^j_i = -1[agent i collides in
rollout j]``, the group-relative advantage ``A^j_i = R^j_i - mean_j' R^j'_i`` WITHOUT division by
the std, the ratio ``pi_phi / pi_old`` of each sampled token, the k3 KL to the frozen reference
``pi_ref`` (the ``--init`` checkpoint) and the objective
``J = mean_j mean_i mean_t [min(r A, clip(r, 1 - eps_low, 1 + eps_high) A) - beta D_KL]``.

Unlike GRPO: rewards and advantages are per agent (an agent is compared with itself across the
G rollouts of its scene), there is no division by the group std (scenario difficulty bias), and
the clip is asymmetric (``eps_high > eps_low``, "clip-higher").

``pi_old`` is the policy as it is when the iteration's rollouts are drawn. The optimiser only
steps after the whole effective batch has been accumulated, so during the first PPO epoch the
policy still equals ``pi_old``: its detached teacher-forced log-probs of that epoch ARE the
``pi_old`` log-probs (ratio exactly 1), with no second copy and no extra forward; later PPO epochs
reuse them. Re-scoring runs in eval mode (no dropout / history dropping) for the same reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from grbo.model.state import LAYER_MODULES
from grbo.train.posttrain_config import PosttrainConfig
from grbo.train.rl_losses import grbo_objective, group_advantages, k3_kl, nested_mean
from grbo.train.rollout_batch import collect_rollouts, future_inputs, rollout_stats, score_tokens, shared_context

# Parameters CAT-K fine-tunes (reference section 3.5): the agent layers and the head, i.e. the
# modules after a TeacherContext; everything else is frozen by default.
TRAINABLE_DEFAULT = LAYER_MODULES


def default_freeze(policy: torch.nn.Module) -> tuple[str, ...]:
    """Map encoder and agent input embeddings: every top-level module but the agent attention
    layers and the head (CAT-K's trainable set, reference sections 3.5 and 8.13)."""
    return tuple(n for n, _ in policy.named_children() if n not in TRAINABLE_DEFAULT
                 and any(p.numel() for p in getattr(policy, n).parameters()))


@dataclass
class RLBatch:
    """One micro-batch of rollouts prepared for the RL losses (all detached)."""

    inputs: Any  # PolicyInputs of the B scenes
    rollout_inputs: Any  # R-row PolicyInputs with the sampled future
    tokens: Tensor  # [R, A, 16]
    mask: Tensor  # [R, A, 16]
    reward: Tensor  # [R, A]
    adv: Tensor  # [R, A]
    logp_ref: Tensor  # [R, A, 16]
    rollout_logp: Tensor  # [R, A, 16] as reported by the engine (diagnostic only)
    logp_old: Tensor | None = None  # [R, A, 16], set in PPO epoch 0
    context: Any = None  # shared TeacherContext of the rollout rows (``shared_context``), or None


class RLMethodBase:
    """Shared collect/score logic of GRBO and REINFORCE (rollouts with the RL sampler)."""

    name = "rl"

    def __init__(self, cfg: PosttrainConfig, policy: torch.nn.Module, ref: torch.nn.Module, vocab: Any,
                 engine: Any) -> None:
        from grbo.sampling.base import bind

        self.cfg, self.policy, self.ref, self.vocab, self.engine = cfg, policy, ref, vocab, engine
        kw: dict[str, Any] = {"k": cfg.top_k} if cfg.sampler in ("top_k", "catk", "warm_k") else {}
        if cfg.temperature != 1.0 or cfg.sampler in ("top_k", "temperature"):
            kw["temperature"] = cfg.temperature
        self.sampler = bind(cfg.sampler, **kw)
        self.default_freeze = default_freeze(policy)
        self.vocab_size = int(vocab.size)

    @property
    def group_size(self) -> int:
        return self.cfg.group_size

    def collect(self, scn: Any, gen: torch.Generator) -> tuple[RLBatch, dict[str, float], float]:
        g = self.group_size
        c = collect_rollouts(self.engine, self.policy, scn, self.sampler, g, gen, self.cfg.reward)
        reward = c.terms.reward
        adv = self.advantages(reward)
        with torch.no_grad():
            inputs = c.ro.inputs
            r_inputs = future_inputs(c.ro)
            ctx = shared_context(self.policy, inputs, r_inputs, g, c.ro)
            ref_scored, _ = score_tokens(self.ref, inputs, r_inputs, c.ro.tokens, g, context=ctx)
        batch = RLBatch(inputs=inputs, rollout_inputs=r_inputs, tokens=c.ro.tokens, mask=c.mask,
                        reward=reward, adv=adv, logp_ref=ref_scored.logp, rollout_logp=c.ro.logp, context=ctx)
        stats = rollout_stats(c, g, adv, self.vocab_size)
        _, n_rollouts = nested_mean(torch.zeros_like(c.mask, dtype=torch.float32), c.mask)
        return batch, stats, float(n_rollouts)

    def advantages(self, reward: Tensor) -> Tensor:
        raise NotImplementedError

    def score(self, batch: RLBatch):
        self.policy.eval()  # dropout off: epoch-0 ratios are exactly 1
        scored, _ = score_tokens(self.policy, batch.inputs, batch.rollout_inputs, batch.tokens,
                                 self.group_size, context=batch.context)
        return scored

    def common_stats(self, batch: RLBatch, logp: Tensor, entropy: Tensor) -> dict[str, float]:
        m = batch.mask
        if not bool(m.any()):
            return {}
        gap = (batch.rollout_logp - logp.detach())[m].abs()
        return {"train/entropy_norm": float(entropy[m].mean()) / math.log(self.vocab_size),
                "train/logp_mean": float(logp.detach()[m].mean()),
                "rollout/logp_gap_max": float(gap.max())}


class GRBOMethod(RLMethodBase):
    """GRBO: group-relative advantages, asymmetric clipped ratio, k3 KL to pi_ref."""

    name = "grbo"

    def advantages(self, reward: Tensor) -> Tensor:
        return group_advantages(reward, self.group_size, normalize_std=self.cfg.normalize_std)

    def loss(self, batch: RLBatch, ppo_epoch: int) -> tuple[Tensor, dict[str, float]]:
        scored = self.score(batch)
        if batch.logp_old is None:
            if ppo_epoch != 0:
                raise RuntimeError("GRBO: pi_old log-probs are set in PPO epoch 0")
            batch.logp_old = scored.logp.detach()
        cfg = self.cfg
        loss, _, st = grbo_objective(scored.logp, batch.logp_old, batch.logp_ref, batch.adv, batch.mask,
                                     eps_low=cfg.eps_low, eps_high=cfg.eps_high, beta=cfg.beta,
                                     entropy=scored.entropy)
        stats = {"train/objective": st.objective, "train/surrogate": st.surrogate, "train/kl": st.kl,
                 "train/clip_frac": st.clip_frac, "train/ratio_mean": st.ratio_mean,
                 "train/ratio_max": st.ratio_max, **self.common_stats(batch, scored.logp, scored.entropy)}
        return loss, stats


def kl_to_reference(logp: Tensor, logp_ref: Tensor, mask: Tensor) -> float:
    """Nested-mean k3 KL of the sampled tokens (logging for the non-KL methods)."""
    value, _ = nested_mean(k3_kl(logp.detach(), logp_ref), mask)
    return float(value)


class GRBOTrainer:
    """Convenience wrapper: ``GRBOTrainer(cfg).fit(init, out)`` runs the shared loop with GRBO."""

    def __init__(self, cfg: PosttrainConfig) -> None:
        if cfg.method != "grbo":
            import dataclasses

            cfg = dataclasses.replace(cfg, method="grbo")
        self.cfg = cfg

    def fit(self, init: str, out: str, **kw: Any):
        from grbo.train.posttrain import posttrain

        return posttrain(self.cfg, init, out, **kw)
