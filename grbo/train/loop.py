"""The Lightning loop of pre-training: trainer, atomic checkpoints, resume, and the final export.

Layout of a run folder ``OUT`` (``trainer.out_dir`` or ``--out``):

    OUT/config.yaml                 the resolved config of the latest (re)start
    OUT/checkpoints/last.ckpt       Lightning checkpoint (model, optimizer, scheduler, loops, RNG)
    OUT/checkpoints/step0000500.ckpt  the newest periodic checkpoint
    OUT/checkpoints/config.yaml     resolved config, rewritten beside every checkpoint save
    OUT/csv/version_N/metrics.csv   per-step metrics (one version per start or resume)
    OUT/tensorboard/version_N/      TensorBoard events
    OUT/policy.pt                   grbo checkpoint (policy + vocabulary + config), for
                                    ``grbo rollout / evaluate / posttrain --checkpoint``

Every checkpoint file is written to a temporary file and renamed (``grbo.fsutil``), so a kill never
leaves a truncated checkpoint behind. Resuming restores model, optimizer, LR scheduler, loop counters,
RNG states and the data position; the LR schedule keeps the length it was started with (a resume
with a larger ``max_steps`` trains on at the schedule's floor).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO

from grbo.errors import ConfigError
from grbo.fsutil import atomic_torch_save, atomic_write_text
from grbo.hardware import split_cpu_threads, warn_if_slow_bf16
from grbo.tokens.vocab import MotionVocab
from grbo.train.config import PretrainConfig, dump_config, save_config, to_dict
from grbo.train.data import SceneDataModule
from grbo.train.imitation import ImitationModule

PRECISION = {"fp32": "32-true", "bf16": "bf16-mixed"}
LAST = "last.ckpt"
POLICY_FILE = "policy.pt"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint IO that writes atomically and leaves the resolved config beside it."""

    def __init__(self, config_yaml: str) -> None:
        super().__init__()
        self.config_yaml = config_yaml

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any,
                        storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO does not take storage_options")
        path = Path(path)
        atomic_torch_save(checkpoint, path)
        atomic_write_text(path.parent / "config.yaml", self.config_yaml)


@dataclass(frozen=True)
class PretrainResult:
    out_dir: Path
    policy_path: Path | None  # None on non-zero DDP ranks
    last_checkpoint: Path
    global_step: int
    metrics: dict[str, float]


def load_vocab(cfg: PretrainConfig) -> MotionVocab:
    """The run's vocabulary ("default" = the one shipped with grbo); errors name the file."""
    return MotionVocab.default() if cfg.vocab == "default" else MotionVocab.load(cfg.vocab)


def build_trainer(cfg: PretrainConfig, callbacks: Sequence[Callback] = (), *,
                  has_val: bool = False) -> L.Trainer:
    """A Lightning trainer for ``cfg.trainer`` (DDP when strategy=ddp and devices/nodes > 1)."""
    t, out = cfg.trainer, Path(cfg.trainer.out_dir)
    ckpt = ModelCheckpoint(dirpath=out / "checkpoints", filename="step{step:07d}",
                           auto_insert_metric_name=False, every_n_train_steps=t.checkpoint_every,
                           save_last=True, save_top_k=1, save_on_train_epoch_end=False)
    val = {"val_check_interval": t.val_every, "check_val_every_n_epoch": None} if has_val and t.val_every \
        else {"limit_val_batches": 0}
    on_cpu = t.accelerator == "cpu" or (t.accelerator == "auto" and not torch.cuda.is_available())
    if t.precision == "bf16" and on_cpu:
        warn_if_slow_bf16("cpu", "pre-training")
    if on_cpu and t.devices > 1 and (threads := split_cpu_threads(t.devices)) is not None:
        torch.set_num_threads(threads)  # CPU DDP: the ranks of a node share its cores
    strategy: Any = t.strategy
    if t.strategy == "ddp":
        from lightning.pytorch.strategies import DDPStrategy

        strategy = DDPStrategy(find_unused_parameters=False)
    return L.Trainer(
        max_steps=t.max_steps, max_epochs=t.max_epochs, precision=PRECISION[t.precision],
        accelerator=t.accelerator, devices=t.devices, num_nodes=t.num_nodes, strategy=strategy,
        gradient_clip_val=cfg.optim.grad_clip or None, gradient_clip_algorithm="norm",
        log_every_n_steps=t.log_every, callbacks=[*callbacks, ckpt],
        logger=[CSVLogger(out, name="csv"),
                TensorBoardLogger(out, name="tensorboard", default_hp_metric=False)],
        plugins=[AtomicCheckpointIO(dump_config(cfg))], use_distributed_sampler=False,
        num_sanity_val_steps=0, enable_progress_bar=t.progress_bar, enable_model_summary=False,
        default_root_dir=out, **val)


def resolve_resume(cfg: PretrainConfig, resume: bool | str | None) -> Path | None:
    """``True`` -> OUT/checkpoints/last.ckpt; a string -> that file; errors name the path."""
    if not resume:
        return None
    path = Path(cfg.trainer.out_dir) / "checkpoints" / LAST if resume is True else Path(resume)
    if not path.is_file():
        raise ConfigError(f"--resume: no checkpoint at {path} (was the run started with this --out?)")
    return path


def run_pretrain(cfg: PretrainConfig, *, resume: bool | str | None = False,
                 callbacks: Sequence[Callback] = ()) -> PretrainResult:
    """Train ``cfg`` (optionally continuing from a checkpoint) and export OUT/policy.pt."""
    out = Path(cfg.trainer.out_dir)
    ckpt_path = resolve_resume(cfg, resume)
    vocab = load_vocab(cfg)
    L.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    module = ImitationModule(cfg, vocab)
    data = SceneDataModule(cfg.data, cfg.trainer.seed)
    trainer = build_trainer(cfg, callbacks, has_val=bool(cfg.data.val))
    if trainer.is_global_zero:
        save_config(cfg, out / "config.yaml")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*does not have many workers.*")
        warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
        warnings.filterwarnings("ignore", message="Checkpoint directory .* exists and is not empty")
        # our EpochBatchSampler resumes mid-epoch from global_step (data.py), Lightning cannot see that
        warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before")
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None)
    last = out / "checkpoints" / LAST
    trainer.save_checkpoint(last)  # the exact end state (periodic saves may lag max_steps)
    policy_path = None
    if trainer.is_global_zero:
        policy_path = export_policy(module, cfg, out / POLICY_FILE, trainer.global_step)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    return PretrainResult(out, policy_path, last, int(trainer.global_step), metrics)


def export_policy(module: ImitationModule, cfg: PretrainConfig, path: Path, step: int) -> Path:
    """Write the grbo checkpoint (policy weights, model config, vocabulary) plus config.yaml beside it."""
    from grbo.model.checkpoint import save_checkpoint

    extra = {"kind": "pretrain", "global_step": step, "config": to_dict(cfg)}
    save_checkpoint(path, module.policy.cpu(), module.vocab.to("cpu"), extra)
    save_config(cfg, path.with_suffix(".yaml"))
    return path


def with_out_dir(cfg: PretrainConfig, out: str | None) -> PretrainConfig:
    """``cfg`` with ``trainer.out_dir`` replaced (the CLI's ``--out``)."""
    if not out:
        return cfg
    return dataclasses.replace(cfg, trainer=dataclasses.replace(cfg.trainer, out_dir=str(out)))
