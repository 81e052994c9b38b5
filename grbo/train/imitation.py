"""Imitation pre-training: a LightningModule around ``SmartPolicy`` (next-token prediction).

Per batch (all on the training device, vectorised over scenes and agents):
``tokenize`` (rolling matching, reference 2.2) -> ``filter_far_from_av`` (reference 1.1) ->
``build_inputs`` -> teacher-forced ``policy(inputs)`` over slots 0 .. 16 (slot s predicts slot
s + 1) -> the next-token loss over output slots 1 .. 16 (reference 4; ``ntp_targets``), with the
vocabulary head run for the loss entries only (the same value as ``next_token_loss`` of all logits).

Resumability: the checkpoint carries the global RNG states (CPU, CUDA, numpy, python) and they are
put back right before the first batch after a restore, so dropout and history dropping draw the
same numbers as in an uninterrupted run; the data order comes from ``data.EpochBatchSampler``.
"""

from __future__ import annotations

import hashlib
import math
import random
import time
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from grbo.constants import NUM_TOKEN_SLOTS
from grbo.errors import ConfigError, GrboError
from grbo.model.config import MEMORY_OPTIONS, ModelConfig
from grbo.model.inputs import build_inputs
from grbo.model.policy import SmartPolicy
from grbo.tokens.match import tokenize
from grbo.tokens.vocab import MotionVocab
from grbo.train.config import PretrainConfig, to_dict
from grbo.train.data import TrainBatch, filter_far_from_av
from grbo.train.losses import FIRST_PRED_SLOT, TokenLoss, ntp_targets, token_cross_entropy

CKPT_KEY = "grbo"


class NonFiniteLossError(GrboError):
    """The training loss became NaN or inf."""


def vocab_fingerprint(vocab: MotionVocab) -> str:
    """Short content hash of a vocabulary's token trajectories (checkpoint/vocabulary checks)."""
    arr = np.ascontiguousarray(vocab.traj.detach().cpu().numpy().astype(np.float32))
    return hashlib.sha256(arr.tobytes()).hexdigest()[:16]


def rng_state() -> dict[str, Any]:
    """Global RNG states of torch (CPU and every CUDA device), numpy and python, as tensors and
    plain Python values only (so ``torch.load(weights_only=True)`` reads them)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {"torch": torch.get_rng_state(),
                             "numpy": (name, torch.from_numpy(keys.astype(np.int64)), int(pos),
                                       int(has_gauss), float(cached)),
                             "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


class WarmupCosine:
    """LR factor: linear warm-up over ``warmup`` steps, then cosine from 1 to ``floor`` at ``total``.

    A callable object (not a lambda) so ``LambdaLR`` can save and restore it.
    """

    def __init__(self, warmup: int, total: int, floor: float) -> None:
        self.warmup, self.total, self.floor = int(warmup), max(int(total), 1), float(floor)

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / self.warmup
        progress = min(max((step - self.warmup) / max(self.total - self.warmup, 1), 0.0), 1.0)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


class ImitationModule(L.LightningModule):
    """Next-token-prediction training of a ``SmartPolicy`` (``self.policy``) on ``TrainBatch``es."""

    def __init__(self, cfg: PretrainConfig, vocab: MotionVocab) -> None:
        super().__init__()
        if vocab.size != cfg.model.vocab_size:
            raise ConfigError(f"model.vocab_size={cfg.model.vocab_size} but the vocabulary {cfg.vocab} has "
                              f"{vocab.size} tokens per type")
        self.cfg = cfg
        self.vocab = vocab
        self.policy = SmartPolicy(cfg.model, vocab)
        self._pending_rng: dict[str, Any] | None = None
        self._last_step_end: float | None = None

    # ---- the step -------------------------------------------------------------------------
    def compute_loss(self, batch: TrainBatch) -> TokenLoss:
        """Teacher-forced NTP loss of one batch (B scenes)."""
        scn = batch.scene
        vocab = self.vocab.to(scn.device)
        tokens = filter_far_from_av(tokenize(scn, vocab), scn, self.cfg.data.max_av_distance)
        train_mask = batch.train_mask & scn.agents.mask
        labels, mask = ntp_targets(tokens.token, tokens.valid, train_mask)  # output slots 1 .. 16
        # slots 0 .. 16 (the output at slot 17 predicts nothing, and slot 17 changes no earlier
        # output); the head runs for the loss entries only
        rows = F.pad(mask, (FIRST_PRED_SLOT, 0))  # [B, A, 17]
        logits = self.policy(build_inputs(scn, vocab, tokens).slots(NUM_TOKEN_SLOTS - 1), rows=rows)
        picked = labels[mask]
        return token_cross_entropy(logits, picked, torch.ones_like(picked, dtype=torch.bool),
                                   label_smoothing=self.cfg.optim.label_smoothing)

    def training_step(self, batch: TrainBatch, batch_idx: int) -> torch.Tensor:
        out = self.compute_loss(batch)
        bad = not bool(torch.isfinite(out.loss))
        if self.trainer.strategy.reduce_boolean_decision(bad, all=False):
            raise NonFiniteLossError(
                f"non-finite training loss ({out.loss.item()}) at step {self.global_step} "
                f"(epoch {self.current_epoch}, scenes {list(batch.scene.scenario_id)}); lower optim.lr, "
                f"check the data, or resume from the last checkpoint")
        b = batch.num_scenes
        self.log("train/loss", out.loss.detach(), prog_bar=True, batch_size=b)
        self.log("train/nll", out.nll, batch_size=b)
        self.log("train/acc", out.accuracy, prog_bar=True, batch_size=b)
        self.log("train/tokens", out.count.float(), batch_size=b)
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], batch_size=b)
        return out.loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        # Throughput over the whole step period (data, forward, backward, optimizer) of all ranks.
        now = time.perf_counter()
        if self._last_step_end is not None:
            b = batch.num_scenes
            rate = b * self.trainer.world_size / max(now - self._last_step_end, 1e-9)
            self.log("train/scenes_per_s", rate, prog_bar=True, batch_size=b)
        self._last_step_end = now

    def validation_step(self, batch: TrainBatch, batch_idx: int) -> None:
        out = self.compute_loss(batch)
        b = batch.num_scenes
        self.log("val/loss", out.loss, batch_size=b, sync_dist=True)
        self.log("val/acc", out.accuracy, batch_size=b, sync_dist=True, prog_bar=True)

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        return batch.to(device) if isinstance(batch, TrainBatch) else super().transfer_batch_to_device(
            batch, device, dataloader_idx)

    # ---- optimisation ---------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        o = self.cfg.optim
        decay, no_decay = [], []
        for name, p in self.policy.named_parameters():
            if p.requires_grad:
                (no_decay if p.dim() < 2 or "norm" in name.lower() else decay).append(p)
        opt = torch.optim.AdamW([{"params": decay, "weight_decay": o.weight_decay},
                                 {"params": no_decay, "weight_decay": 0.0}], lr=o.lr, betas=o.betas)
        total = self.cfg.trainer.max_steps
        if total <= 0:
            total = int(self.trainer.estimated_stepping_batches)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, WarmupCosine(o.warmup_steps, total, o.min_lr_ratio))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ---- checkpoints ----------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[CKPT_KEY] = {"rng": rng_state(), "vocab_fingerprint": vocab_fingerprint(self.vocab),
                                "model_config": to_dict(self.cfg.model), "config": to_dict(self.cfg)}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        meta = checkpoint.get(CKPT_KEY)
        if meta is None:
            raise ConfigError("checkpoint was not written by grbo pretrain (no 'grbo' section)")
        if meta["vocab_fingerprint"] != vocab_fingerprint(self.vocab):
            raise ConfigError(f"checkpoint was trained with another vocabulary (fingerprint "
                              f"{meta['vocab_fingerprint']}) than {self.cfg.vocab} "
                              f"({vocab_fingerprint(self.vocab)})")
        mine = to_dict(self.cfg.model)
        saved = meta["model_config"]
        # memory options change what training stores, not the model: they may differ on resume; keys
        # added to ModelConfig after the checkpoint was written count with their defaults
        defaults = to_dict(ModelConfig())
        diff = sorted(k for k in set(mine) | set(saved)
                      if k not in MEMORY_OPTIONS and mine.get(k) != saved.get(k, defaults.get(k)))
        if diff:
            k = diff[0]
            raise ConfigError(f"checkpoint model differs from the config: model.{k}="
                              f"{saved.get(k)!r} in the checkpoint, {mine.get(k)!r} in the config")
        self._pending_rng = meta["rng"]

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # Restore RNG as late as possible: nothing between the restore and this batch may draw.
        if self._pending_rng is not None:
            set_rng_state(self._pending_rng)
            self._pending_rng = None
