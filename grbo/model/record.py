"""Recording the teacher-forcing context during incremental decoding.

Each ``SmartPolicy.step`` computes, for the one new slot, exactly what a teacher-forced pass over
the same tokens and poses computes for that slot before its agent layers: the slot input and the
edges (neighbourhoods and relative embeddings). With ``begin(..., record=True)`` the steps keep
these pieces, and ``context_from_record`` assembles them into the ``TeacherContext`` of slots
0 .. t-1, so that re-scoring a rollout (post-training) need not recompute the map-agent search and
the per-edge Fourier embeddings. Neighbour lists of different steps have different widths; they are
padded with masked entries, which attention ignores exactly.

Shapes: B scenes, G rollouts per scene, N = B*G rows, A agents, T slots, n neighbours, h hidden.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.model.packed import RelTable
from grbo.model.state import DecodeCache, Edges, TeacherContext


@dataclass
class StepRecord:
    """What one decoded slot contributes to a TeacherContext (rows of ``group_size`` per scene)."""

    x: Tensor  # [N, A, 1, h] slot input
    edges: Edges  # of the one slot: m_* [b, G*A, n], a_* [N, A, n], t_* [N, A, 1, span]
    group_size: int


def expand_record(rec: StepRecord, g: int) -> StepRecord:
    """A record of B rows (group size 1) as B*G rows (each row g times in a row)."""
    if g == 1:
        return rec
    rep = lambda t: t.repeat_interleave(g, 0)  # noqa: E731
    e = rec.edges

    def per_scene(t: Tensor) -> Tensor:  # [B, Q, ...] queries of one row -> [B, g*Q, ...]
        return t.unsqueeze(1).expand(t.shape[0], g, *t.shape[1:]).reshape(t.shape[0], g * t.shape[1], *t.shape[2:])

    return StepRecord(x=rep(rec.x), group_size=rec.group_size * g, edges=Edges(
        valid=rep(e.valid), t_src=e.t_src, t_mask=rep(e.t_mask), t_rel=e.t_rel.with_pos(rep(e.t_rel.pos)),
        m_idx=per_scene(e.m_idx), m_mask=per_scene(e.m_mask), m_rel=e.m_rel.with_pos(per_scene(e.m_rel.pos)),
        a_idx=rep(e.a_idx), a_mask=rep(e.a_mask), a_rel=e.a_rel.with_pos(rep(e.a_rel.pos))))


def _pad_last(ts: list[Tensor], dim: int, fill: float | bool | int) -> list[Tensor]:
    """Pad tensors along ``dim`` to the largest size (neighbour axis)."""
    n = max(t.shape[dim] for t in ts)
    out = []
    for t in ts:
        if t.shape[dim] < n:
            shape = list(t.shape)
            shape[dim] = n - t.shape[dim]
            t = torch.cat([t, t.new_full(shape, fill)], dim)
        out.append(t)
    return out


def _join(rels: list[RelTable], pos: list[Tensor]) -> tuple[Tensor, list[Tensor]]:
    """The rows of several RelTables in one table, and each one's positions ``pos`` shifted to it."""
    offsets = [0]
    for r in rels[:-1]:
        offsets.append(offsets[-1] + r.rows.shape[0])
    return torch.cat([r.rows for r in rels], 0), [p + o for p, o in zip(pos, offsets)]


def context_from_record(cache: DecodeCache) -> TeacherContext:
    """The TeacherContext of the slots 0 .. cache.t - 1 decoded with recording on."""
    recs: list[StepRecord] | None = cache.record
    if not recs:
        raise ValueError("context_from_record: the cache recorded nothing (begin(..., record=True))")
    if any(r.group_size != cache.group_size for r in recs):
        raise ValueError("context_from_record: records of different group sizes")
    es = [r.edges for r in recs]
    b, t = cache.map_enc.feat.shape[0], len(recs)
    n_rows, a = recs[0].x.shape[:2]
    m_idx = torch.stack(_pad_last([e.m_idx for e in es], -1, 0), 2)  # [b, G*A, T, n]
    m_mask = torch.stack(_pad_last([e.m_mask for e in es], -1, False), 2)
    m_rows, m_pos = _join([e.m_rel for e in es], _pad_last([e.m_rel.pos for e in es], -1, 0))
    m_pos = torch.stack(m_pos, 2)  # [b, G*A, T, n]
    a_idx = torch.stack(_pad_last([e.a_idx for e in es], -1, 0), 1)  # [N, T, A, n]
    a_mask = torch.stack(_pad_last([e.a_mask for e in es], -1, False), 1)
    a_rows, a_pos = _join([e.a_rel for e in es], _pad_last([e.a_rel.pos for e in es], -1, 0))
    a_pos = torch.stack(a_pos, 1)
    t_rows, t_pos = _join([e.t_rel for e in es], [e.t_rel.pos for e in es])
    edges = Edges(
        valid=torch.cat([e.valid for e in es], 2), t_src=torch.cat([e.t_src for e in es], 0),
        t_mask=torch.cat([e.t_mask for e in es], 2), t_rel=RelTable(t_rows, torch.cat(t_pos, 2)),
        m_idx=m_idx.reshape(b, -1, m_idx.shape[-1]), m_mask=m_mask.reshape(b, -1, m_mask.shape[-1]),
        m_rel=RelTable(m_rows, m_pos.reshape(b, -1, m_pos.shape[-1])),
        a_idx=a_idx.reshape(n_rows * t, a, -1), a_mask=a_mask.reshape(n_rows * t, a, -1),
        a_rel=RelTable(a_rows, a_pos.reshape(n_rows * t, a, -1)))
    x = torch.cat([r.x for r in recs], 2)
    return TeacherContext(x=x, edges=edges, map_enc=cache.map_enc, group_size=cache.group_size)
