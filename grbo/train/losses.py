"""Supervised token losses: next-token prediction (imitation) and its masks, reference section 4.

Slot convention (``grbo.constants``): 18 token slots at step indices 5, 10, ..., 90; slots 0 and 1
are history. The policy's output at slot s predicts the token of slot s + 1, and training uses the
outputs at slots 1 .. 16, i.e. the targets of slots 2 .. 17 (motions 10->15 .. 85->90).

The RL objectives (GRBO, REINFORCE) live in ``grbo.train.rl_losses``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from grbo.constants import NUM_HISTORY_SLOTS, NUM_TOKEN_SLOTS

# Output slots that carry a loss: 1 .. 16 (predicting slots 2 .. 17).
FIRST_PRED_SLOT = NUM_HISTORY_SLOTS - 1
LAST_PRED_SLOT = NUM_TOKEN_SLOTS - 2


@dataclass(frozen=True)
class TokenLoss:
    """A masked token cross-entropy and its diagnostics (all 0-dim tensors)."""

    loss: Tensor  # mean cross-entropy over masked entries, nats (with label smoothing if any)
    nll: Tensor  # mean negative log-likelihood of the label (no smoothing), nats; detached
    accuracy: Tensor  # top-1 accuracy over masked entries, in [0, 1]; detached
    count: Tensor  # number of masked entries (int64); detached


def token_cross_entropy(logits: Tensor, labels: Tensor, mask: Tensor, *,
                        label_smoothing: float = 0.0) -> TokenLoss:
    """Masked mean cross-entropy of ``logits [..., K]`` against ``labels [...]`` (int64 ids).

    ``mask [...]`` bool selects the entries that count; masked-out labels may hold anything (they are
    clamped to 0 before the gather). Computed in float32 whatever the logits' dtype (bf16 autocast),
    without boolean indexing so it never syncs the device. An all-False mask gives loss 0 (with a
    zero gradient), not NaN.
    """
    if logits.shape[:-1] != labels.shape or labels.shape != mask.shape:
        raise ValueError(f"token_cross_entropy: logits {tuple(logits.shape)}, labels "
                         f"{tuple(labels.shape)} and mask {tuple(mask.shape)} disagree")
    k = logits.shape[-1]
    flat = logits.reshape(-1, k).float()
    safe = torch.where(mask, labels, torch.zeros_like(labels)).reshape(-1).long()
    weight = mask.reshape(-1).to(flat.dtype)
    count = weight.sum()
    denom = count.clamp(min=1.0)
    ce = F.cross_entropy(flat, safe, reduction="none", label_smoothing=label_smoothing)
    loss = (ce * weight).sum() / denom
    with torch.no_grad():
        logp = torch.log_softmax(flat, -1)
        nll = (-logp.gather(-1, safe[:, None]).squeeze(-1) * weight).sum() / denom
        correct = (flat.argmax(-1) == safe).to(flat.dtype)
        accuracy = (correct * weight).sum() / denom
    return TokenLoss(loss=loss, nll=nll, accuracy=accuracy, count=count.long())


def ntp_targets(token: Tensor, valid: Tensor, train_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Labels and loss mask for the outputs at slots 1 .. 16.

    token [B, A, 18] int64 (the rolling-matching tokens: in plain imitation the best token from the
    tokenized pose of slot s to the logged pose of slot s + 1 is exactly the matched token of slot
    s + 1), valid [B, A, 18] bool, train_mask [B, A] bool
    -> (labels [B, A, 16], mask [B, A, 16]): mask = prediction slot valid & target slot valid &
    train_mask.
    """
    s0, s1 = FIRST_PRED_SLOT, LAST_PRED_SLOT + 1
    labels = token[:, :, s0 + 1 : s1 + 1]
    mask = valid[:, :, s0:s1] & valid[:, :, s0 + 1 : s1 + 1] & train_mask[:, :, None]
    return labels, mask


def next_token_loss(logits: Tensor, token: Tensor, valid: Tensor, train_mask: Tensor, *,
                    label_smoothing: float = 0.1) -> TokenLoss:
    """Imitation NTP loss (reference section 4).

    logits [B, A, 18, K] (output at slot s predicts slot s + 1), token [B, A, 18] int64,
    valid [B, A, 18] bool, train_mask [B, A] bool -> TokenLoss averaged over the masked
    (agent, slot) entries of output slots 1 .. 16.
    """
    if logits.dim() != 4 or logits.shape[2] != NUM_TOKEN_SLOTS:
        raise ValueError(f"next_token_loss: logits have shape {tuple(logits.shape)}, expected [B, A, "
                         f"{NUM_TOKEN_SLOTS}, K]")
    labels, mask = ntp_targets(token, valid, train_mask)
    pred = logits[:, :, FIRST_PRED_SLOT : LAST_PRED_SLOT + 1]
    return token_cross_entropy(pred, labels, mask, label_smoothing=label_smoothing)
