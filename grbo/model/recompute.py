"""Memory-lean relative edge embeddings for training: recompute the Fourier MLPs in backward.

The relative Fourier embedding of an edge (``FourierEmbedding``, then ``normalize_rel``) keeps
about a dozen [E, h] intermediates per input component for backward (angles, cos, sin, hidden
layers, LayerNorm statistics, ...). On real scenes E is large (map-map edges: S ~ 4,000 segments
x up to 100 neighbours per scene; map-agent edges: A x T agent slots x 64), and these
intermediates were most of the peak memory of a training step. ``embed_edges`` instead runs the
rows in chunks under ``torch.utils.checkpoint`` (non-reentrant): only each chunk's input rows
[c, D] and the final [E, h] output are kept, and backward re-runs one chunk at a time. The
forward values are bit-identical to the plain path (same row chunks, same kernels); gradients
agree to rounding (they are accumulated chunk by chunk). The attention layers' own per-edge
intermediates have the same option (``ModelConfig.recompute_attention``,
``GatedAttention.forward_gathered``).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from grbo.model.attention import normalize_rel
from grbo.model.embed import _ROW_CHUNK, FourierEmbedding, FourierTable

RECOMPUTE_CHUNK_ROWS = 4 * _ROW_CHUNK  # rows per checkpointed chunk (a multiple of the embed chunk)


def embed_edges(emb: FourierEmbedding, feat: Tensor, table: FourierTable | None = None, *,
                recompute: bool = False, chunk_rows: int = RECOMPUTE_CHUNK_ROWS) -> Tensor:
    """``normalize_rel(emb(feat, table=table))``: edge features feat [..., D] -> [..., h].

    With ``recompute`` (and autograd recording, and some parameter of ``emb`` requiring grad) the
    rows are embedded in chunks of ``chunk_rows`` (a multiple of the embedding's own row chunk,
    so the arithmetic is the same) whose intermediates are recomputed in backward instead of
    stored. Otherwise this is the plain call. Edge features need no gradient (they come from
    the data); gradients reach ``emb``'s parameters (and a ``table``'s, through its values).
    """
    if chunk_rows <= 0 or chunk_rows % _ROW_CHUNK:
        raise ValueError(f"embed_edges: chunk_rows={chunk_rows} must be a positive multiple of {_ROW_CHUNK}")
    lead, d = feat.shape[:-1], feat.shape[-1]
    flat = feat.reshape(-1, d)
    wants_grad = torch.is_grad_enabled() and any(p.requires_grad for p in emb.parameters())
    if not (recompute and wants_grad) or flat.shape[0] == 0:
        return normalize_rel(emb(feat, table=table))
    parts = [checkpoint(_embed_rows, emb, flat[i:i + chunk_rows], table, use_reentrant=False,
                        preserve_rng_state=False)  # no random ops inside
             for i in range(0, flat.shape[0], chunk_rows)]
    out = torch.cat(parts, 0) if len(parts) != 1 else parts[0]
    return out.reshape(*lead, out.shape[-1])


def _embed_rows(emb: FourierEmbedding, rows: Tensor, table: FourierTable | None) -> Tensor:
    """One chunk: rows [c, D] -> normalised embedding [c, h]."""
    return normalize_rel(emb(rows, table=table))
