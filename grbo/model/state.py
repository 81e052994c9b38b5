"""Decoding state of ``SmartPolicy``: the map encoding, the edges of a decoding pass, the
teacher-forcing context and the incremental-decoding cache (plain dataclasses of tensors).

Shape letters as in ``grbo.model.policy``: B scenes, G rollouts per scene, N = R = B*G rows,
A agents, T slots, S map segments, h hidden width, n neighbours per query.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.model.embed import FourierTable, VerifiedTable
from grbo.model.grid import GridIndex
from grbo.model.packed import RelTable


@dataclass(frozen=True)
class MapFrame:
    """Geometry and attributes of B scenes' map segments, before any feature (``SmartPolicy.map_frame``)."""

    pose: Tensor  # [B, S, 3] segment start and orientation, working frame
    valid: Tensor  # [B, S]
    attrs: tuple[Tensor, ...]  # shape [B, S, 2P] float; point type, polygon, light [B, S] int64
    grid: GridIndex | None  # segments bucketed for the map-to-agent search (large maps)


@dataclass
class MapEncoding:
    """Encoded map of B scenes, reusable across rollouts and calls."""

    feat: Tensor  # [B, S, h]
    pose: Tensor  # [B, S, 3] segment start and orientation, working frame
    valid: Tensor  # [B, S]
    kv: list[tuple[Tensor, Tensor]]  # per agent layer: map-to-agent keys, values [B, S, inner]
    grid: GridIndex | None = None  # segments bucketed for the map-to-agent search (large maps)

    def to_dtype(self, dtype: torch.dtype) -> MapEncoding:
        """The same encoding with features and keys/values in ``dtype`` (poses stay as they are)."""
        kv = [(k.to(dtype), v.to(dtype)) for k, v in self.kv]
        return dataclasses.replace(self, feat=self.feat.to(dtype), kv=kv)


@dataclass
class Edges:
    """Neighbourhoods of one decoding pass and their normalised relative embeddings.
    R rows, A agents, T slots, b = R / group_size scenes; n neighbours per query."""

    valid: Tensor  # [R, A, T] agent slots that are queries (the others' outputs are never read)
    t_src: Tensor  # [T, span] source slot of each temporal edge
    t_mask: Tensor  # [R, A, T, span]
    t_rel: RelTable  # pos [R, A, T, span]
    m_idx: Tensor  # [b, G*A*T, n] map segments of each agent slot
    m_mask: Tensor  # [b, G*A*T, n]
    m_rel: RelTable  # pos [b, G*A*T, n]
    a_idx: Tensor  # [R*T, A, n] agents at the same slot and row
    a_mask: Tensor  # [R*T, A, n]
    a_rel: RelTable  # pos [R*T, A, n]


@dataclass
class TeacherContext:
    """Everything a teacher-forced pass computes before its agent layers: slot inputs, the map
    encoding and the edges. It depends only on the ``CONTEXT`` modules, so two policies whose
    CONTEXT modules are equal and frozen (post-training: the policy and its reference) can share
    one, and so can all PPO epochs over a batch of rollouts (``forward(..., context=)``)."""

    x: Tensor  # [R, A, T, h] slot inputs
    edges: Edges
    map_enc: MapEncoding  # of the rows (or scenes, see group_size); its kv are recomputed per policy
    group_size: int


# Modules a TeacherContext is computed with: all but the agent layers and the head.
LAYER_MODULES = ("t_layers", "pl2a_layers", "a2a_layers", "head", "goal_emb")


@dataclass
class DecodeCache:
    """State of incremental decoding for N = B*G rollout rows (mutated by ``step``)."""

    map_enc: MapEncoding
    group_size: int
    table: Tensor  # [3, K, h] token embeddings
    ttype: Tensor  # [N, A]
    agent_cat: Tensor  # [N, A, 1, h] kind + shape embedding
    goal: Tensor  # [N, A, 2]
    goal_valid: Tensor  # [N, A]
    pose: Tensor  # [N, A, 18, 3] poses of processed slots
    keep: Tensor  # [N, A, 18] slots visible to temporal attention
    k_t: list[Tensor]  # per layer [N, A, 18, inner]
    v_t: list[Tensor]
    t: int = 0  # next slot to process
    tables: dict[str, FourierTable | VerifiedTable | None] | None = None  # edge-embedding tables (cfg.edge_table_size)
    record: list | None = None  # StepRecords of decoded slots (``begin(..., record=True)``), else None
