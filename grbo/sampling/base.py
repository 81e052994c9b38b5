"""What a sampler sees at one decoding step, and the registry of sampling strategies.

A sampler is ``fn(logits [N, K], ctx: StepContext, gen: torch.Generator | None, **kw) -> ids [N]``
(N = rollout rows x agents, flattened). Randomness enters only through ``gen`` (None: torch's
global generator). A new strategy is a new function plus ``@register("name")``, not a branch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from grbo.errors import ConfigError

Sampler = Callable[..., Tensor]
SAMPLERS: dict[str, Sampler] = {}
# Modules whose import registers the built-in strategies (missing ones are skipped).
_BUILTIN_MODULES = ("top_k", "catk", "warm_k", "best_of_n")


@dataclass(frozen=True)
class StepContext:
    """One decoding step of the rollout engine; N rows (rollout row x agent, flattened).

    All poses are (x, y, heading) in the engine's working frame, a rigid transform of the scene
    frame (the SDC pose at step 10), so distances are the scene frame's.
    """

    step: int  # token step 0 .. 15 (slot step + 2)
    pose: Tensor  # [N, 3] current pose (start of the token to choose)
    ttype: Tensor  # [N] int64 vocabulary row
    box: Tensor  # [N, 2] canonical box length, width of the token type (matching geometry)
    active: Tensor  # [N] bool, rows that are simulated (the others' ids are ignored)
    target: Tensor | None = None  # [N, 3] pose to stay near at the token's end (log or plan)
    target_valid: Tensor | None = None  # [N] bool
    end_pose_fn: Callable[[Tensor], Tensor] | None = field(default=None, repr=False)

    def candidate_end_poses(self, ids: Tensor) -> Tensor:
        """Where candidate tokens would end: ids [N, k] -> poses [N, k, 3]."""
        if self.end_pose_fn is None:
            raise ValueError("StepContext has no end_pose_fn: the engine did not provide token geometry")
        return self.end_pose_fn(ids)

    def token_end_pose(self, vocab_size: int) -> Tensor:
        """End poses of every token, [N, K, 3] (memory N x K x 3: prefer candidate_end_poses)."""
        ids = torch.arange(vocab_size, device=self.pose.device).expand(self.pose.shape[0], -1)
        return self.candidate_end_poses(ids)


def register(name: str) -> Callable[[Sampler], Sampler]:
    """Decorator: add a sampler to ``SAMPLERS`` under ``name``."""
    def deco(fn: Sampler) -> Sampler:
        SAMPLERS[name] = fn
        return fn
    return deco


def get_sampler(name: str) -> Sampler:
    """The registered sampler ``name`` (built-in modules are imported first)."""
    for mod in _BUILTIN_MODULES:
        try:
            importlib.import_module(f"grbo.sampling.{mod}")
        except ModuleNotFoundError as e:
            if e.name != f"grbo.sampling.{mod}":
                raise
    if name not in SAMPLERS:
        raise ConfigError(f"sampler {name!r} unknown; registered samplers are {sorted(SAMPLERS)}")
    return SAMPLERS[name]


def top_k_rows(logits: Tensor, k: int, *, sorted: bool = True) -> tuple[Tensor, Tensor]:
    """``logits.topk(k, dim=-1)`` (values and their columns, [N, k] each; descending unless
    ``sorted=False``, then in no particular order), exact, faster on CPUs for a wide vocabulary:
    the k largest values lie in the k chunks with the largest maxima, so only those k * c candidates
    go through the top-k (2048 columns, k = 48: 384 candidates). Chunk j holds the columns j, j + V/c,
    j + 2 V/c, ..., so that its maximum is a reduction over the outer axis of a [N, c, V/c] view (4x
    faster on CPUs than maxima of c adjacent columns). Ties at the k-th value may pick other columns
    of that value than ``topk`` does. Elsewhere (GPUs, narrow rows): ``topk``."""
    n, v = logits.shape
    k = min(k, v)
    c = 1
    while c < 8 and v % (2 * c) == 0 and 2 * c * k * 4 <= v:
        c *= 2
    if logits.device.type != "cpu" or c < 4 or n == 0:
        return logits.topk(k, dim=-1, sorted=sorted)
    w = v // c  # chunks
    chunk = logits.reshape(n, c, w).amax(1).topk(k, dim=-1, sorted=False).indices  # [N, k] chunks holding the k largest
    cols = (chunk.unsqueeze(-1) + torch.arange(0, v, w, device=logits.device)).view(n, k * c)  # their columns
    val, pos = logits.gather(1, cols).topk(k, dim=-1, sorted=sorted)
    return val, cols.gather(1, pos)


def sample_categorical(logits: Tensor, gen: torch.Generator | None) -> Tensor:
    """One draw per row from softmax(logits): logits [N, k] -> indices [N] into the k columns."""
    probs = torch.softmax(logits.float(), -1)
    return torch.multinomial(probs, 1, generator=gen).squeeze(-1)


def bind(name_or_fn: str | Sampler, **kw: Any) -> Sampler:
    """A sampler with its keyword options fixed: ``bind("top_k", k=48)(logits, ctx, gen)``."""
    fn = get_sampler(name_or_fn) if isinstance(name_or_fn, str) else name_or_fn
    if not kw:
        return fn

    def bound(logits: Tensor, ctx: StepContext, gen: torch.Generator | None) -> Tensor:
        return fn(logits, ctx, gen, **kw)
    bound.__name__ = getattr(fn, "__name__", "sampler")
    return bound
