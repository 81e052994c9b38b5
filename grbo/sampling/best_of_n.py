"""Best-of-N test-time scaling with hybrid candidate sets (method.md, section 5).

At each replanning step the planner draws ``n_warm`` Warm-K rollouts (consistency scaling: the
first ``T_w`` token steps stay near the previous plan) and ``n_topk`` plain Top-K rollouts
(reactivity scaling), scores each candidate and keeps the best. The paper's ego score is

    S^j = - 1/T sum_t ( w_c Colli^j_t + w_a |Accel^j_t| )

over the T = 80 planned 10 Hz steps of the ego. Two options go beyond the paper (it names them
as limitations): a multi-agent **global** score, ``S_ego + w_others * mean_{i != ego} S_i``,
so that the ego prefers plans under which the other agents also stay collision-free and
smooth; and an **adaptive** ``T_w`` chosen per replanning step from how well fresh Top-K
samples agree with the previous plan (``adaptive_t_warm``).

This module depends only on torch: per-step collision and acceleration come in as tensors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from grbo.errors import ConfigError

ScoreKind = Literal["ego", "global"]


@dataclass(frozen=True)
class BestOfNConfig:
    """Candidate-set sizes, sampling and score weights of the hybrid Best-of-N planner."""

    n_warm: int = 8  # Warm-K rollouts per replanning step
    n_topk: int = 8  # Top-K rollouts per replanning step
    k: int = 8  # top-K for both samplers
    t_warm: int = 2  # T_w: token steps that follow the previous plan
    w_collision: float = 20.0  # w_c
    w_accel: float = 1.0  # w_a, per m/s^2
    score: ScoreKind = "ego"
    w_others: float = 1.0  # weight of the other agents' mean score ("global" only)
    adaptive_t_warm: bool = False  # choose T_w per step from plan agreement (needs n_topk > 0)
    t_warm_max: int = 4  # adaptive: the largest T_w
    agree_lo: float = 0.5  # adaptive: metres of disagreement at or below which T_w = t_warm_max
    agree_hi: float = 2.0  # adaptive: metres at or above which T_w = 0

    def __post_init__(self) -> None:
        checks = {
            "n_warm": self.n_warm >= 0, "n_topk": self.n_topk >= 0, "k": self.k >= 1,
            "t_warm": 0 <= self.t_warm <= 16, "w_collision": self.w_collision >= 0,
            "w_accel": self.w_accel >= 0, "score": self.score in ("ego", "global"),
            "w_others": self.w_others >= 0, "t_warm_max": 0 <= self.t_warm_max <= 16,
            "agree_hi": self.agree_hi > self.agree_lo >= 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"BestOfNConfig.{name}={getattr(self, name)!r} is out of range")
        if self.n_warm + self.n_topk < 1:
            raise ConfigError(f"BestOfNConfig: n_warm={self.n_warm} + n_topk={self.n_topk}: "
                              "need >= 1 candidate")
        if self.adaptive_t_warm and self.n_topk < 1:
            raise ConfigError("BestOfNConfig.adaptive_t_warm needs n_topk >= 1 (it compares Top-K samples)")

    @property
    def num_candidates(self) -> int:
        return self.n_warm + self.n_topk


def ego_score(collision: Tensor, accel: Tensor, valid: Tensor | None = None, *,
              w_collision: float, w_accel: float) -> Tensor:
    """The paper's ego score.

    collision [..., T] bool (ego overlaps any agent at step t), accel [..., T] m/s^2,
    valid [..., T] (steps that count; default all) -> S [...] (higher is better, <= 0).
    """
    cost = w_collision * collision.to(accel.dtype) + w_accel * accel.abs()
    if valid is None:
        return -cost.mean(-1)
    v = valid.to(accel.dtype)
    return -(cost * v).sum(-1) / v.sum(-1).clamp_min(1.0)


def global_score(collision: Tensor, accel: Tensor, valid: Tensor, ego: Tensor | int, *,
                 w_collision: float, w_accel: float, w_others: float) -> Tensor:
    """Multi-agent score: the ego's score plus ``w_others`` times the mean score of the other
    valid agents. collision [G, A, T] bool, accel [G, A, T], valid [G, A, T], ego index -> [G]."""
    per_agent = ego_score(collision, accel, valid, w_collision=w_collision, w_accel=w_accel)  # [G, A]
    ego_idx = torch.as_tensor(ego, device=per_agent.device).reshape(-1)
    is_ego = torch.zeros(per_agent.shape[-1], dtype=torch.bool, device=per_agent.device)
    is_ego[ego_idx] = True
    other = valid.any(-1) & ~is_ego  # [G, A]
    n = other.sum(-1).clamp_min(1)
    others = (per_agent * other).sum(-1) / n
    return per_agent[:, ego_idx].sum(-1) + w_others * others


def adaptive_t_warm(topk_pose: Tensor, prev_pose: Tensor, prev_valid: Tensor, cfg: BestOfNConfig) -> int:
    """Pick T_w from plan agreement (beyond the paper).

    topk_pose [G, H, 2]: the ego's token-end positions of fresh Top-K candidates for the first
    H >= t_warm_max token steps; prev_pose [H, 2] / prev_valid [H]: the previous plan, aligned.
    Disagreement d = min over candidates of the mean distance to the previous plan over the
    first ``t_warm_max`` steps: if some fresh sample still follows the old plan (d small) the
    old plan is still plausible and Warm-K may commit for long; if none does (d large: the
    scene changed), Warm-K rollouts must be free to react. T_w goes linearly from
    ``t_warm_max`` at ``agree_lo`` to 0 at ``agree_hi``. No previous plan -> 0.
    """
    h = cfg.t_warm_max
    ok = prev_valid[:h]
    if h == 0 or not bool(ok.any()):
        return 0
    dist = torch.linalg.norm(topk_pose[:, :h] - prev_pose[None, :h], dim=-1)  # [G, h]
    d = float(((dist * ok).sum(-1) / ok.sum()).min())
    frac = (cfg.agree_hi - d) / (cfg.agree_hi - cfg.agree_lo)
    return int(round(h * min(max(frac, 0.0), 1.0)))


def choose_best(score: Tensor) -> int:
    """Index of the best candidate (first of ties). score [G] -> int."""
    return int(torch.argmax(score))
