"""REINFORCE baseline (method.md, section 3): the policy gradient of the same per-agent reward as
GRBO, with no group-relative baseline and no clipping (and no KL term):
``J = mean_j mean_i mean_t [R^j_i log pi_phi(a^j_i,t | ...)]``.

It shares rollouts (top-k, G per scene), rewards, re-scoring and logging with GRBO; the KL to the
reference and the ratio to pi_old are logged but do not enter the loss.
"""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.train.grbo import RLBatch, RLMethodBase, kl_to_reference
from grbo.train.rl_losses import reinforce_objective


class ReinforceMethod(RLMethodBase):
    name = "reinforce"

    def advantages(self, reward: Tensor) -> Tensor:
        return reward  # no baseline: the raw reward weights the log-probabilities

    def loss(self, batch: RLBatch, ppo_epoch: int) -> tuple[Tensor, dict[str, float]]:
        scored = self.score(batch)
        if batch.logp_old is None:
            batch.logp_old = scored.logp.detach()
        loss, _, _ = reinforce_objective(scored.logp, batch.reward, batch.mask)
        with torch.no_grad():
            ratio = torch.exp(scored.logp - batch.logp_old)[batch.mask]
        stats = {"train/kl": kl_to_reference(scored.logp, batch.logp_ref, batch.mask),
                 "train/ratio_mean": float(ratio.mean()) if ratio.numel() else 1.0,
                 "train/ratio_max": float(ratio.max()) if ratio.numel() else 1.0,
                 **self.common_stats(batch, scored.logp, scored.entropy)}
        return loss, stats
