"""Typed configuration of RL / closed-loop post-training (GRBO, CAT-K SFT, REINFORCE).

Defaults are the paper's (method.md, section 4): G = 8 rollouts, beta = 0.1, eps_low = 0.2,
eps_high = 0.4, 10 epochs over 10% of the training scenes, an effective batch of 80 scenes through
gradient accumulation, no std normalisation of advantages, collision-only reward. The CAT-K
numbers (K = 32 closest-among-top-K, lr 5e-5, grad clip 0.5, frozen map encoder and input
embeddings) follow the reference, section 5. ``configs/train/posttrain_*.yaml`` hold small diffs
(CPU-scaled profiles among them); the loader rejects unknown keys and takes dotted overrides.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from grbo.errors import ConfigError
from grbo.train.config import SynthSpec

METHODS = ("grbo", "catk", "reinforce")


@dataclass(frozen=True)
class RewardConfig:
    """Per-agent reward ``R_i = -w_c 1[collides] - w_o 1[off road] - w_r realism_penalty_i``.

    Collision-only by default (the paper). The realism term is a kinematic-plausibility penalty
    in [0, 1] (see ``grbo.train.rewards.kinematic_penalty``) with type-specific limits below.
    """

    collision: float = 1.0  # weight of -1[the agent's box overlaps another at any 10 Hz step]
    offroad: float = 0.0  # weight of -1[a vehicle leaves the road at any step]; 0 = off
    realism: float = 0.0  # weight of -kinematic_penalty; 0 = off
    accel_limit: tuple[float, float, float] = (6.0, 4.0, 5.0)  # m/s^2, vehicle/pedestrian/cyclist
    yaw_rate_limit: tuple[float, float, float] = (0.8, 3.0, 1.5)  # rad/s
    lat_accel_limit: tuple[float, float, float] = (5.0, 4.0, 4.0)  # m/s^2 (v * yaw rate)

    def __post_init__(self) -> None:
        for name in ("collision", "offroad", "realism"):
            if getattr(self, name) < 0:
                raise ConfigError(f"reward.{name}={getattr(self, name)}: weights must be >= 0")
        for name in ("accel_limit", "yaw_rate_limit", "lat_accel_limit"):
            v = tuple(getattr(self, name))
            if len(v) != 3 or min(v) <= 0:
                raise ConfigError(f"reward.{name}={v}: need three positive limits "
                                  "(vehicle, pedestrian, cyclist)")
            object.__setattr__(self, name, tuple(float(x) for x in v))


@dataclass(frozen=True)
class PosttrainDataConfig:
    """Where the training scenes come from and which deterministic subset is used."""

    train: tuple[str, ...] = ()  # files / globs / directories of Scenario TFRecords or a cache
    synthetic: SynthSpec | None = None  # generated scenes instead of ``train`` (demo, tests)
    subset: float = 0.1  # share of the training scenes used (the paper: 10%)
    subset_seed: int = 0  # the subset is a seeded choice, saved with the run as subset.txt
    max_agents: int = 0  # > 0: keep at most this many agents (nearest the SDC) per scene; 0 = all

    def __post_init__(self) -> None:
        if isinstance(self.train, str):
            object.__setattr__(self, "train", (self.train,))
        object.__setattr__(self, "train", tuple(str(p) for p in self.train))
        if self.train and self.synthetic is not None:
            raise ConfigError(f"data.train={list(self.train)} and data.synthetic={self.synthetic}: "
                              "give one of them")
        if not 0.0 < self.subset <= 1.0:
            raise ConfigError(f"data.subset={self.subset}: must be in (0, 1]")


@dataclass(frozen=True)
class PosttrainConfig:
    """Every knob of post-training. ``method`` picks GRBO, CAT-K SFT or REINFORCE."""

    method: str = "grbo"
    seed: int = 0
    device: str = "auto"  # "auto" = cuda if available, else cpu
    data: PosttrainDataConfig = field(default_factory=PosttrainDataConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # ---- rollouts
    group_size: int = 8  # G rollouts per scene (CAT-K uses 1: its rollouts are near-deterministic)
    sampler: str = "top_k"  # a key of grbo.sampling.SAMPLERS for RL rollouts
    top_k: int = 48  # K of top-k sampling during training rollouts
    temperature: float = 1.0
    catk_k: int = 32  # CAT-K: closest-to-log among the catk_k most likely tokens
    rollout_precision: str = "fp32"  # "bf16": rollouts on a bfloat16 copy (faster; re-scoring stays fp32)
    # ---- objective
    beta: float = 0.1  # weight of the k3 KL to the frozen reference
    eps_low: float = 0.2
    eps_high: float = 0.4
    normalize_std: bool = False  # divide advantages by the group std (ablation; GRBO: off)
    label_smoothing: float = 0.0  # CAT-K cross entropy
    # ---- optimisation
    epochs: int = 10  # passes over the subset
    effective_batch: int = 80  # scenes per optimiser step (gradient accumulation)
    micro_batch: int = 4  # scenes per rollout / forward-backward chunk
    ppo_epochs: int = 1  # optimiser steps per batch of rollouts
    lr: float = 5e-5
    lr_schedule: str = "cosine"  # "cosine" (to lr * lr_final_ratio) or "constant"
    lr_final_ratio: float = 0.05
    lr_warmup: int = 0  # optimiser steps of linear warm-up (tames Adam's first, sign-like steps)
    weight_decay: float = 0.01
    grad_clip: float = 0.5  # max global grad norm; 0 = off
    freeze: tuple[str, ...] | None = None  # module-name prefixes to freeze; None = the method's default
    max_iterations: int = 0  # > 0: stop after this many iterations (smoke runs); 0 = epochs decide
    # ---- logging / checkpoints
    log_every: int = 1  # iterations between TensorBoard/CSV rows
    ckpt_every: int = 1  # iterations between atomic checkpoints

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"method={self.method!r}: choose one of {', '.join(METHODS)}")
        checks = [
            ("group_size", self.group_size >= 1), ("top_k", self.top_k >= 1), ("catk_k", self.catk_k >= 1),
            ("temperature", self.temperature > 0), ("beta", self.beta >= 0),
            ("eps_low", 0 <= self.eps_low < 1), ("eps_high", self.eps_high >= 0),
            ("epochs", self.epochs >= 1), ("effective_batch", self.effective_batch >= 1),
            ("micro_batch", self.micro_batch >= 1), ("ppo_epochs", self.ppo_epochs >= 1),
            ("lr", self.lr > 0), ("lr_final_ratio", 0 <= self.lr_final_ratio <= 1), ("lr_warmup", self.lr_warmup >= 0),
            ("weight_decay", self.weight_decay >= 0), ("grad_clip", self.grad_clip >= 0),
            ("log_every", self.log_every >= 1), ("ckpt_every", self.ckpt_every >= 1),
            ("label_smoothing", 0 <= self.label_smoothing < 1), ("max_iterations", self.max_iterations >= 0),
            ("rollout_precision", self.rollout_precision in ("fp32", "bf16")),
        ]
        for name, ok in checks:
            if not ok:
                raise ConfigError(f"{name}={getattr(self, name)!r} is out of range")
        if self.method == "grbo" and self.group_size < 2:
            raise ConfigError(f"group_size={self.group_size}: GRBO compares rollouts, need >= 2 "
                              "(or use --method reinforce)")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ConfigError(f"lr_schedule={self.lr_schedule!r}: choose cosine or constant")
        if self.freeze is not None:
            object.__setattr__(self, "freeze", tuple(str(p) for p in self.freeze))

    @property
    def accumulation(self) -> int:
        """Micro-batches per optimiser step."""
        return -(-self.effective_batch // self.micro_batch)
