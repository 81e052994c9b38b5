"""CAT-K closed-loop supervised fine-tuning (method.md section 3; reference sections 4, 5, 8.3, 8.13).

Per scene: one rollout of 16 token steps with the "closest among top-K" rule (of the ``catk_k``
most likely tokens take the one whose end box is nearest the LOGGED next pose; agents without a
valid logged next pose take the most likely token), drawn by the shared engine with the
``catk`` sampler. Loss: cross entropy at every output slot s = 1..16 towards the RECOVERY token,
the best token over the FULL vocabulary from the rolled-out pose of slot s (slot 1: the tokenized
pose at step 10) to the raw logged pose of slot s + 1 (``grbo.tokens.match.best_token``, summed
corner distance of the canonical boxes), masked to simulated agents whose prediction and target
slots are both valid; label smoothing ``cfg.label_smoothing`` (CAT-K: 0).

The map encoder and the agent input embeddings are frozen (``default_freeze``), as CAT-K does;
the loss forward runs in training mode (dropout and history dropping on), as CAT-K's does.
Rollouts are drawn in eval mode and re-scored teacher-forced, which gives the same tokens'
logits as CAT-K's in-rollout logits because temporal attention is causal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from grbo.constants import NUM_HISTORY_SLOTS, NUM_TOKEN_SLOTS
from grbo.train.grbo import default_freeze, kl_to_reference
from grbo.train.losses import token_cross_entropy
from grbo.train.posttrain_config import PosttrainConfig
from grbo.train.rollout_batch import (
    PRED,
    collect_rollouts,
    entropy_norm,
    future_inputs,
    repeat_map_encoding,
    rollout_stats,
    score_tokens,
)


@dataclass
class CatkBatch:
    inputs: Any  # PolicyInputs of the B scenes
    rollout_inputs: Any  # B-row inputs with the rolled-out future
    tokens: Tensor  # [B, A, 16] sampled (closest-to-log) tokens
    labels: Tensor  # [B, A, 16] recovery tokens for outputs 1..16
    label_mask: Tensor  # [B, A, 16]
    mask: Tensor  # [B, A, 16] sampled tokens that count (for the KL log)
    logp_ref: Tensor  # [B, A, 16] reference log-probs of the sampled tokens


def recovery_labels(rollout_inputs: Any, vocab: Any) -> tuple[Tensor, Tensor]:
    """Recovery targets of outputs 1..16 from R-row teacher-forcing inputs (working frame).

    -> (labels [R, A, 16] int64, mask [R, A, 16] bool): label = best token over the full vocabulary
    from the input pose of slot s to the logged pose of slot s + 1; mask = slot s valid & logged
    slot s + 1 valid & agent simulated.
    """
    from grbo.tokens.match import best_token

    inp = rollout_inputs
    s0, s1 = NUM_HISTORY_SLOTS - 1, NUM_TOKEN_SLOTS - 1  # outputs 1..16 predict slots 2..17
    cur = inp.pose[:, :, s0:s1]
    target = inp.gt_pose[:, :, s0 + 1:s1 + 1]
    ttype = inp.ttype.unsqueeze(-1).expand(cur.shape[:-1])
    labels = best_token(cur, target, ttype, vocab)
    mask = inp.valid[:, :, s0:s1] & inp.gt_valid[:, :, s0 + 1:s1 + 1] & inp.sim_mask.unsqueeze(-1)
    return labels, mask


class CatkMethod:
    """CAT-K SFT as a post-training method of the shared loop (one rollout per scene)."""

    name = "catk"
    group_size = 1

    def __init__(self, cfg: PosttrainConfig, policy: torch.nn.Module, ref: torch.nn.Module, vocab: Any,
                 engine: Any) -> None:
        from grbo.sampling.base import bind

        self.cfg, self.policy, self.ref, self.vocab, self.engine = cfg, policy, ref, vocab, engine
        self.sampler = bind("catk", k=cfg.catk_k)
        self.default_freeze = default_freeze(policy)
        self.vocab_size = int(vocab.size)

    def collect(self, scn: Any, gen: torch.Generator) -> tuple[CatkBatch, dict[str, float], float]:
        c = collect_rollouts(self.engine, self.policy, scn, self.sampler, 1, gen, self.cfg.reward,
                             target="log")
        with torch.no_grad():
            inputs = c.ro.inputs
            r_inputs = future_inputs(c.ro)
            labels, label_mask = recovery_labels(r_inputs, self.vocab)
            ref_scored, _ = score_tokens(self.ref, inputs, r_inputs, c.ro.tokens, 1)
        batch = CatkBatch(inputs=inputs, rollout_inputs=r_inputs, tokens=c.ro.tokens, labels=labels,
                          label_mask=label_mask, mask=c.mask, logp_ref=ref_scored.logp)
        stats = rollout_stats(c, 1, None, self.vocab_size)
        return batch, stats, float(label_mask.sum())

    def loss(self, batch: CatkBatch, ppo_epoch: int) -> tuple[Tensor, dict[str, float]]:
        self.policy.train()
        enc = repeat_map_encoding(self.policy.encode_map(batch.inputs), 1)
        logits = self.policy(batch.rollout_inputs, map_enc=enc)[:, :, PRED]  # [B, A, 16, K]
        ce = token_cross_entropy(logits, batch.labels, batch.label_mask,
                                 label_smoothing=self.cfg.label_smoothing)
        with torch.no_grad():
            logp_all = torch.log_softmax(logits.float(), -1)
            logp = logp_all.gather(-1, batch.tokens.clamp(min=0).unsqueeze(-1)).squeeze(-1)
            entropy = -(logp_all.exp() * logp_all).sum(-1)
        stats = {"train/ce": float(ce.loss.detach()), "train/recovery_nll": float(ce.nll),
                 "train/recovery_acc": float(ce.accuracy),
                 "train/kl": kl_to_reference(logp, batch.logp_ref, batch.mask),
                 "train/entropy_norm": entropy_norm(entropy, batch.mask, self.vocab_size)}
        return ce.loss, stats
