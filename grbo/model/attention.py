"""Gated attention over sparse neighbourhoods (reference section 3.1), in pure PyTorch.

Instead of an edge list with scatter-softmax, every query gathers a fixed number ``n`` of
neighbour keys (indices [.., n] plus a mask), so attention is a dense op over [.., n] and the cost
grows with queries x n, never with the square of the scene. ``radius_neighbors`` finds the
neighbours (nearest ``n`` inside a radius), chunked so that memory stays bounded.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from grbo.geometry import wrap_angle
from grbo.model.embed import parameter_versions
from grbo.model.gather import RowIndex, take_rows
from grbo.model.shared_rel import SharedRel, rel_scores, rel_sum

_CHUNK_ELEMENTS = 1 << 22  # distance entries per chunk of the neighbour search


def radius_neighbors(query_xy: Tensor, key_xy: Tensor, radius: float, max_neighbors: int, *,
                     query_valid: Tensor, key_valid: Tensor,
                     exclude_self: bool = False) -> tuple[Tensor, Tensor]:
    """The (at most) ``max_neighbors`` nearest valid keys within ``radius`` of each query.

    query_xy [B, Q, 2], key_xy [B, N, 2] (same frame, metres), query_valid [B, Q], key_valid [B, N];
    ``exclude_self`` drops key q for query q (queries and keys are the same set, Q = N).
    Returns idx [B, Q, n] int64 into the key axis and mask [B, Q, n] bool, nearest first; n is
    the largest neighbour count of any query (>= 1, <= max_neighbors): columns no query uses are
    trimmed, so sparse scenes pay for the neighbours they have, not for the cap. Masked entries
    point at key 0. Distances are computed elementwise (not through a matmul) so
    that the same query gives the same neighbours whatever the batch it sits in.
    """
    b, q, n_keys = query_xy.shape[0], query_xy.shape[1], key_xy.shape[1]
    if n_keys == 0:
        shape = (b, q, 1)
        return (torch.zeros(shape, dtype=torch.long, device=query_xy.device),
                torch.zeros(shape, dtype=torch.bool, device=query_xy.device))
    n = min(max_neighbors, n_keys)
    chunk = max(1, _CHUNK_ELEMENTS // max(1, b * n_keys))
    idx_parts, mask_parts = [], []
    for start in range(0, q, chunk):
        qs = query_xy[:, start:start + chunk]
        d2 = (qs.unsqueeze(2) - key_xy.unsqueeze(1)).square().sum(-1)  # [B, c, N]
        bad = ~(key_valid.unsqueeze(1) & query_valid[:, start:start + chunk].unsqueeze(2))
        bad = bad | (d2 > radius * radius)
        if exclude_self:
            rows = torch.arange(start, start + qs.shape[1], device=d2.device)
            bad = bad | (rows.unsqueeze(1) == torch.arange(n_keys, device=d2.device)).unsqueeze(0)
        keys = torch.arange(n_keys, device=d2.device).expand_as(d2)
        val, idx = tie_broken(d2.masked_fill(bad, float("inf")), keys).topk(n, dim=-1, largest=False, sorted=True)
        ok = val < EXCLUDED_KEY
        idx_parts.append(idx.masked_fill(~ok, 0))
        mask_parts.append(ok)
    idx, mask = torch.cat(idx_parts, 1), torch.cat(mask_parts, 1)
    used = max(1, int(mask.sum(-1).max())) if mask.numel() else 1
    return idx[..., :used], mask[..., :used]


def tie_broken(d2: Tensor, key_index: Tensor) -> Tensor:
    """Squared distances [..., N] (inf = excluded) as int64 sort keys: the float32 bit pattern of
    the distance (monotonic for values >= 0) in the high 32 bits and the key index in the low
    ones, so that equal distances order by key index (lower first) and the nearest-n choice is the
    same whatever the search (full or grid) and the candidate order. Keys below ``EXCLUDED_KEY``
    are finite distances. (An integer top-k is about twice as fast as a float64 one on CPUs.)"""
    bits = d2.float().contiguous().view(torch.int32).to(torch.int64)
    return (bits << 32) | key_index.to(torch.int64)


EXCLUDED_KEY = 0x7F800000 << 32  # tie_broken of +inf with key index 0


def gather_rows(values: Tensor, idx: Tensor) -> Tensor:
    """values [B, N, C], idx [B, Q, n] -> [B, Q, n, C] (values[b, idx[b, q, j]]).

    One ``index_select`` of whole rows over the flattened [B*N, C] table (faster than ``gather``
    with an index expanded over C)."""
    b, q, n = idx.shape
    n_keys, c = values.shape[1], values.shape[-1]
    flat = flat_key_rows(idx, n_keys)
    return values.reshape(b * n_keys, c).index_select(0, flat.reshape(-1)).reshape(b, q, n, c)


def flat_key_rows(idx: Tensor, n_keys: int) -> Tensor:
    """Per-scene key indices idx [B, ...] (into each scene's ``n_keys`` keys) as rows of the
    scenes' keys flattened to [B * n_keys, ...]; same shape as idx."""
    if idx.shape[0] == 1:
        return idx
    offset = torch.arange(idx.shape[0], device=idx.device) * n_keys
    return idx + offset.view(-1, *([1] * (idx.dim() - 1)))


def rows_read(idx: Tensor, mask: Tensor, num_rows: int) -> Tensor:
    """Which of ``num_rows`` key rows some masked neighbour entry reads: idx [..] int64 rows,
    mask [..] bool (same shape) -> [num_rows] bool."""
    hits = torch.zeros(num_rows, dtype=torch.int32, device=idx.device)
    return hits.index_add_(0, idx.reshape(-1), mask.reshape(-1).to(torch.int32)) > 0


def edge_features(src: Tensor, dst: Tensor) -> Tensor:
    """``relative_pose_features`` of poses: src [..., 3], dst [..., 3] (broadcastable) -> [..., 3]."""
    return relative_pose_features(src[..., :2], src[..., 2], dst[..., :2], dst[..., 2])


def relative_pose_features(src_xy: Tensor, src_heading: Tensor, dst_xy: Tensor,
                           dst_heading: Tensor) -> Tensor:
    """Edge features src -> dst: [distance, angle of (src - dst) in dst's heading frame, wrapped
    heading difference src - dst]. xy [..., 2], heading [...] (broadcastable) -> [..., 3]."""
    offset = src_xy - dst_xy
    c, s = torch.cos(dst_heading), torch.sin(dst_heading)
    along = offset[..., 0] * c + offset[..., 1] * s
    across = offset[..., 1] * c - offset[..., 0] * s
    dist = torch.sqrt(offset.square().sum(-1))
    angle = torch.atan2(across, along)
    return torch.stack([dist, angle, wrap_angle(src_heading - dst_heading)], -1)


@dataclass(frozen=True)
class IndexedNeighbours:
    """Neighbourhoods of E queries as rows of flat tables, for ``GatedAttention.forward_indexed``
    (built once per pass and shared by its layers). n neighbour columns, H heads, h rel width."""

    key_rows: Tensor  # [E * n] int64 rows of the key table
    value_rows: Tensor  # [E * H, n] int64 rows of the value table viewed as [M * H, head_dim]
    bias: Tensor  # [E, 1, n] 0 on edges, the dtype's lowest value on masked columns
    has_edge: Tensor  # [E, 1] 1 where the query has an edge, else 0 (its aggregate is zero)
    rel: Tensor | None  # [E, n, h] the edges' normalised relative embeddings
    rel_rows: Tensor | None  # [E * H, n] int64 rows of ``rel`` viewed as [E * n, h], per (query, head)

    @staticmethod
    def build(idx: Tensor, mask: Tensor, rel: Tensor | None, heads: int, dtype: torch.dtype) -> IndexedNeighbours:
        """idx [E, n] key rows, mask [E, n], rel [E, n, h] (or None), ``heads`` of the layers."""
        e, n = idx.shape
        dev = idx.device
        head = torch.arange(heads, device=dev).view(1, heads, 1)
        bias = torch.zeros(e, 1, n, dtype=dtype, device=dev).masked_fill_(~mask.view(e, 1, n), torch.finfo(dtype).min)
        rel_rows = None
        if rel is not None:
            query = torch.arange(e, device=dev).view(e, 1, 1)
            rel_rows = (query * n + torch.arange(n, device=dev)).expand(e, heads, n).reshape(e * heads, n)
        return IndexedNeighbours(key_rows=idx.reshape(-1), value_rows=(idx.unsqueeze(1) * heads + head).reshape(-1, n),
                                 bias=bias, has_edge=mask.any(-1, keepdim=True).to(dtype), rel=rel, rel_rows=rel_rows)


@dataclass(frozen=True)
class FusedWeights:
    """``GatedAttention``'s projections of the normalised query for ``forward_indexed``: weight
    [3 inner (+ H), h] gives the scaled query, the query part of the gate, the skip value (and the
    scaled q . bk per head); rel_query [H, d, h] Wk per head (applied to the scaled q: q per head is
    8-16 wide, 8x cheaper than projecting the normalised query); rel_value [H*h, inner] the
    block-diagonal Wv; gate_m [inner, inner] the value part of the gate."""

    weight: Tensor
    bias: Tensor
    gate_m: Tensor
    rel_query: Tensor | None = None
    rel_value: Tensor | None = None
    rel_value_bias: Tensor | None = None


class GatedAttention(nn.Module):
    """One SMART attention layer over gathered neighbours (pre-norm, gated update, FFN).

    Queries ``x`` [..., h]; keys and values come pre-projected (``project_source``) and gathered
    per query as [..., n, inner]; the relative (Fourier) embedding r of each edge enters as
    to_k_rel(LN(r)) and to_v_rel(LN(r)) added to keys and values (reference 3.1), computed
    without materialising them per edge: the projections are moved to the query side (the dot
    product with q) and to the aggregated side (after the attention-weighted sum), which is
    exact and costs h x heads instead of h x inner per edge. ``mask`` [..., n] marks real
    edges. A query with no edge gets zero aggregated value (the gate then passes the skip
    projection).
    """

    def __init__(self, hidden_dim: int, num_heads: int, head_dim: int, dropout: float, *,
                 bipartite: bool, has_rel: bool = True) -> None:
        super().__init__()
        h, inner = hidden_dim, num_heads * head_dim
        self.num_heads, self.head_dim, self.scale = num_heads, head_dim, head_dim ** -0.5
        self.norm_src = nn.LayerNorm(h)
        self.norm_dst = nn.LayerNorm(h) if bipartite else self.norm_src
        self.norm_rel = nn.LayerNorm(h) if has_rel else None
        self.to_q = nn.Linear(h, inner)
        self.to_k = nn.Linear(h, inner, bias=False)
        self.to_v = nn.Linear(h, inner)
        self.to_k_rel = nn.Linear(h, inner, bias=False) if has_rel else None
        self.to_v_rel = nn.Linear(h, inner) if has_rel else None
        self.to_s = nn.Linear(h, inner)
        self.to_g = nn.Linear(inner + h, inner)
        self.to_out = nn.Linear(inner, h)
        self.attn_drop = nn.Dropout(dropout)
        self.post_norm = nn.LayerNorm(h)
        self.ff_pre_norm = nn.LayerNorm(h)
        self.ff = nn.Sequential(nn.Linear(h, 4 * h), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                nn.Linear(4 * h, h))
        self.ff_post_norm = nn.LayerNorm(h)

    def project_source(self, x_src: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values of source nodes: x_src [..., h] -> (k, v) [..., inner] each."""
        xs = self.norm_src(x_src)
        return self.to_k(xs), self.to_v(xs)

    def forward(self, x: Tensor, k: Tensor, v: Tensor, rel: Tensor | None, mask: Tensor) -> Tensor:
        """x [..., h], k, v [..., n, inner], rel [..., n, h] the edges' relative embedding already
        normalised by ``normalize_rel`` (or None), mask [..., n] -> [..., h]."""
        xd = self.norm_dst(x)
        lead, n = x.shape[:-1], k.shape[-2]
        q = self.to_q(xd).reshape(-1, self.num_heads * self.head_dim)  # [E, inner], E queries
        e = q.shape[0]
        relf = None if rel is None else rel.reshape(e, n, -1)
        m = self._aggregate(q, k.reshape(e, n, -1), v.reshape(e, n, -1), relf, mask.reshape(e, n))
        return self._update(x, xd, m.reshape(*lead, -1))

    def forward_gathered(self, x: Tensor, k_table: Tensor, v_table: Tensor, idx: Tensor, rel: Tensor | SharedRel | None,
                         mask: Tensor, *, recompute: bool = False, keys: RowIndex | None = None) -> Tensor:
        """``forward`` with each query's keys and values read from the tables k_table, v_table
        [M, inner] by idx [E, n]: x [E, h], rel [E, n, h] or None, mask [E, n] -> [E, h]. With
        ``recompute`` (and autograd recording) the per-edge part (gathers, scores, attention
        weights, weighted sums) runs under a non-reentrant checkpoint: its [E, n, ...]
        intermediates, most of a training step's memory, are rebuilt in backward instead of
        stored (the RNG state is restored, so attention dropout draws the same mask)."""
        xd = self.norm_dst(x)
        q = self.to_q(xd)
        if recompute and torch.is_grad_enabled():
            m = checkpoint(self._gather_aggregate, q, k_table, v_table, idx, rel, mask, keys, use_reentrant=False)
        else:
            m = self._gather_aggregate(q, k_table, v_table, idx, rel, mask, keys)
        return self._update(x, xd, m)

    def _gather_aggregate(self, q: Tensor, k_table: Tensor, v_table: Tensor, idx: Tensor,
                          rel: Tensor | SharedRel | None, mask: Tensor, keys: RowIndex | None = None) -> Tensor:
        """Gather each query's keys and values (idx [E, n] rows of the tables; ``keys``: idx as a
        ``RowIndex``, whose backward is a gather too), then ``_aggregate``."""
        shape = (*idx.shape, k_table.shape[-1])
        keys = keys if keys is not None else RowIndex(idx)
        return self._aggregate(q, take_rows(k_table, keys).view(shape), take_rows(v_table, keys).view(shape), rel, mask)

    def _aggregate(self, q: Tensor, kf: Tensor, vf: Tensor, relf: Tensor | SharedRel | None, mask: Tensor) -> Tensor:
        """Attention-weighted values: q [E, inner], kf, vf [E, n, inner] the gathered keys and values,
        relf [E, n, h] (a ``SharedRel`` when several layers read it under autograd) or None, mask [E, n]
        -> m [E, inner]."""
        hd, d = self.num_heads, self.head_dim
        q = q.reshape(-1, hd, d)  # [E, H, d]
        n = kf.shape[1]
        # [E, n, H]: per-head q . k as one matmul, taken as (Q K^T)^T (CPU batched matmuls are ~2x
        # slower with a narrow last axis, in forward and for the gradient of the queries)
        score = torch.bmm(_head_blocks(q), kf.transpose(1, 2)).transpose(1, 2)
        if relf is not None:
            wk, bk, wv, bv = self._rel_weights()
            # q . (Wk r + bk) = (Wk^T q) . r + q . bk: per query, not per edge
            q_rel = torch.einsum("ehd,hdc->ech", q, wk)  # [E, h, H]
            score = score + (q * bk).sum(-1).unsqueeze(-2)
            if isinstance(relf, SharedRel):
                score = score + rel_scores(relf, q_rel)
            else:
                score = torch.baddbmm(score, relf, q_rel)
        edge = mask.reshape(q.shape[0], n, 1)
        score = score.masked_fill(~edge, torch.finfo(score.dtype).min) * self.scale
        att = torch.softmax(score, dim=-2) * edge.to(score.dtype)  # rows without edges -> 0
        att = self.attn_drop(att).transpose(1, 2)  # [E, H, n]
        # per-head weighted sum of values: the diagonal head blocks of att^T V
        m = torch.bmm(att, vf).unflatten(-1, (hd, d)).diagonal(dim1=1, dim2=2).transpose(1, 2)  # [E, H, d]
        if relf is not None:
            # sum_e a_e (Wv r_e + bv) = Wv (sum_e a_e r_e) + bv sum_e a_e
            r_sum = rel_sum(att, relf) if isinstance(relf, SharedRel) else torch.bmm(att, relf)  # [E, H, h]
            m = m + torch.einsum("ehc,hdc->ehd", r_sum, wv) + att.sum(-1).unsqueeze(-1) * bv
        return m.reshape(q.shape[0], hd * d)

    def forward_indexed(self, x: Tensor, k_table: Tensor, v_table: Tensor, nb: IndexedNeighbours) -> Tensor:
        """``forward`` for inference, reading values straight from the key tables: x [E, h], k_table,
        v_table [M, inner] (rows that ``nb`` indexes) -> [E, h], the same values up to float rounding.
        The attention-weighted sums (of values and of relative embeddings) are ``embedding_bag`` row
        sums (one fused kernel each, about twice as fast on CPUs as the small batched matmuls of
        ``forward``; values are never gathered per edge), scores come out [E, H, n] (softmax over the
        last axis) with the mask as a precomputed bias, and every projection of the normalised query
        is one matmul (``_fused_weights``). Its backward is slow:
        under autograd use ``forward``."""
        hd, d = self.num_heads, self.head_dim
        inner, e, n = hd * d, x.shape[0], nb.bias.shape[-1]
        fw = self._fused_weights(nb.rel is not None)
        xd = self.norm_dst(x)
        proj = F.linear(xd, fw.weight, fw.bias)  # [E, 3 inner (+ H)]: scaled q, gate part, skip (, q . bk)
        q = proj[:, :inner].reshape(e, hd, d)
        kf = k_table.index_select(0, nb.key_rows).view(e, n, inner)
        bias = nb.bias if nb.rel is None else nb.bias + proj[:, 3 * inner:].unsqueeze(-1)
        score = torch.baddbmm(bias, _head_blocks(q), kf.transpose(1, 2))  # [E, H, n]
        if nb.rel is not None:
            q_rel = torch.einsum("ehd,hdc->ehc", q, fw.rel_query)  # [E, H, h]: Wk^T q per head
            score = torch.baddbmm(score, q_rel, nb.rel.transpose(1, 2))
        att = _softmax_last(score).reshape(e * hd, n)
        m = F.embedding_bag(nb.value_rows, v_table.reshape(-1, d), per_sample_weights=att, mode="sum")
        m = m.view(e, inner)
        if nb.rel is not None:
            r_sum = F.embedding_bag(nb.rel_rows, nb.rel.view(e * n, -1), per_sample_weights=att, mode="sum").view(e, -1)
            m = torch.addmm(m + fw.rel_value_bias, r_sum, fw.rel_value)  # + Wv (sum_e a_e r_e) + bv
        m = m * nb.has_edge
        gate = torch.sigmoid(torch.addmm(proj[:, inner:2 * inner], m, fw.gate_m))
        return self._output(x, m + gate * (proj[:, 2 * inner:3 * inner] - m))

    def _fused_weights(self, has_rel: bool) -> FusedWeights:
        """The projections of the normalised query as one matrix (``FusedWeights``); cached until a
        parameter changes (inference only)."""
        used = [self.to_q.weight, self.to_q.bias, self.to_g.weight, self.to_g.bias, self.to_s.weight, self.to_s.bias]
        if has_rel:
            assert self.norm_rel is not None and self.to_k_rel is not None and self.to_v_rel is not None
            used += [self.norm_rel.weight, self.norm_rel.bias, self.to_k_rel.weight, self.to_v_rel.weight,
                     self.to_v_rel.bias]
        key = (has_rel, used[0].dtype, parameter_versions(used))
        cached = self.__dict__.get("_fused")
        if cached is not None and cached[0] == key:
            return cached[1]
        hd, d = self.num_heads, self.head_dim
        inner, h = hd * d, self.to_q.in_features
        wq, bq = self.to_q.weight * self.scale, self.to_q.bias * self.scale  # [inner, h], [inner]
        g_m, g_x = self.to_g.weight[:, :inner], self.to_g.weight[:, inner:]
        ws, bs = [wq, g_x, self.to_s.weight], [bq, self.to_g.bias, self.to_s.bias]
        rel = {}
        if has_rel:
            wk, bk, wv, bv = self._rel_weights()  # [H, d, h], [H, d]
            wqh, bqh = wq.view(hd, d, h), bq.view(hd, d)
            ws.append(torch.einsum("hd,hdx->hx", bk, wqh))  # q . bk per head
            bs.append((bk * bqh).sum(-1))
            rel = dict(rel_query=wk, rel_value=torch.block_diag(*[wv[i].t() for i in range(hd)]),
                       rel_value_bias=bv.reshape(inner))
        out = FusedWeights(weight=torch.cat(ws), bias=torch.cat(bs), gate_m=g_m.t(), **rel)
        self.__dict__["_fused"] = (key, out)
        return out

    def _update(self, x: Tensor, xd: Tensor, m: Tensor) -> Tensor:
        """Gated update, output projection and feed-forward block: x, xd (normalised x) [..., h],
        m [..., inner] the aggregated values -> [..., h]."""
        gate = torch.sigmoid(self.to_g(torch.cat([m, xd], -1)))
        return self._output(x, m + gate * (self.to_s(xd) - m))

    def _output(self, x: Tensor, m: Tensor) -> Tensor:
        """Output projection of the gated values m [..., inner] onto x [..., h], then the
        feed-forward block -> [..., h]."""
        x = x + self.post_norm(self.to_out(m))
        return x + self.ff_post_norm(self.ff(self.ff_pre_norm(x)))

    def _rel_weights(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The relative projections with this layer's LayerNorm affine folded in:
        W (g * n + b) = (W diag g) n + W b. -> wk, wv [H, d, h]; bk, bv [H, d]."""
        assert self.norm_rel is not None and self.to_k_rel is not None and self.to_v_rel is not None
        g, b = self.norm_rel.weight, self.norm_rel.bias
        shape = (self.num_heads, self.head_dim)
        wk, wv = self.to_k_rel.weight, self.to_v_rel.weight  # [inner, h]
        return ((wk * g).unflatten(0, shape), (wk @ b).unflatten(0, shape),
                (wv * g).unflatten(0, shape), (wv @ b + self.to_v_rel.bias).unflatten(0, shape))


def _softmax_last(x: Tensor) -> Tensor:
    """softmax over the last axis (inference; x is consumed). On CPUs torch.softmax is slow over a
    short last axis (< 16: ~3x slower than these three elementwise passes)."""
    if x.shape[-1] >= 16 or x.device.type != "cpu":
        return torch.softmax(x, dim=-1)
    x = x.sub_(x.amax(-1, keepdim=True)).exp_()
    return x.div_(x.sum(-1, keepdim=True))


def _head_blocks(q: Tensor) -> Tensor:
    """Per-head queries q [E, H, d] as a block-diagonal [E, H, H*d] matrix (row j holds head j's
    query in columns j*d .. j*d+d-1), so that it @ keys^T [E, H*d, n] = per-head dot products."""
    e, hd, d = q.shape
    return torch.diag_embed(q.transpose(1, 2)).permute(0, 2, 3, 1).reshape(e, hd, hd * d)


def normalize_rel(rel: Tensor) -> Tensor:
    """LayerNorm without affine of edge embeddings [..., h]: done once and shared by every layer
    (each layer's affine is folded into its projections, ``GatedAttention._rel_weights``). An identity
    affine is passed anyway: the same values and gradients, but torch's CPU kernel takes its vectorised
    path only with one (float32, 64 wide: ~2x faster forward and backward)."""
    h = rel.shape[-1]
    return F.layer_norm(rel, (h,), rel.new_ones(h), rel.new_zeros(h))


def masked_fill_rows(x: Tensor, valid: Tensor) -> Tensor:
    """Zero the rows of x [..., C] where valid [...] is False (keeps padded features finite)."""
    return x * valid.unsqueeze(-1).to(x.dtype)

