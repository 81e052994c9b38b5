"""SmartPolicy: the SMART-style decoder-only motion-token transformer (reference section 3).

A map encoder (run once per scene) and L agent layers, each of temporal self-attention per
agent (causal, at most ``span_slots`` back), map-to-agent attention and agent-agent attention
at the same slot, all over sparse radius neighbourhoods with relative Fourier features. One
head, shared across agent types, gives K logits; the output at slot s predicts slot s + 1.

Two ways to run it that give the same logits: ``forward`` (teacher-forced, all slots at once)
and ``begin`` / ``step`` (incremental; each step processes only the new slot and reads keys and
values of earlier slots from a per-layer cache). Both go through ``_edges`` (neighbourhoods and
relative embeddings) and ``_layers``; ``teacher_context`` exposes the first half so that a
post-training batch computes it once for the policy, its reference and every PPO epoch.

Shape letters: B scenes, G rollouts per scene, N = B*G rollout rows, A agents, T slots,
S map segments, K tokens, h hidden width, n neighbours per query.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import torch
from torch import Tensor, nn

from grbo.constants import NUM_HISTORY_SLOTS, NUM_TOKEN_SLOTS
from grbo.errors import ConfigError
from grbo.model.attention import (
    GatedAttention,
    edge_features,
    flat_key_rows,
    gather_rows,
    masked_fill_rows,
    radius_neighbors,
    relative_pose_features,
    rows_read,
)
from grbo.model.config import AUTO_TABLE, ModelConfig
from grbo.model.embed import FourierEmbedding, FourierTable, MLPEmbedding, MLPLayer, VerifiedTable, init_weights
from grbo.model.grid import maybe_grid, search_neighbors
from grbo.model.inputs import PolicyInputs
from grbo.model.packed import Bucket, RelTable, attend, plan_buckets, real_edge_positions
from grbo.model.record import StepRecord, context_from_record, expand_record
from grbo.model.state import LAYER_MODULES, DecodeCache, Edges, MapEncoding, MapFrame, TeacherContext

NUM_POINT_TYPES, NUM_POLYGON_CLASSES, NUM_LIGHT_CLASSES = 10, 4, 5
NUM_AGENT_KINDS = 4  # AgentKind incl. OTHER
TEMPORAL_TABLE_METRES = 64.0  # temporal edges' distance range in a verified table (4 slots at 32 m/s)
NUM_VOCAB_TYPES = 3


class SmartPolicy(nn.Module):
    """Motion-token policy over a ``MotionVocab`` (``traj [3, K, 6, 3]``, ``contour [3, K, 6, 4, 2]``)."""

    def __init__(self, cfg: ModelConfig, vocab: Any) -> None:
        super().__init__()
        k = int(vocab.contour.shape[1])
        if cfg.vocab_size != k:
            raise ConfigError(f"ModelConfig.vocab_size={cfg.vocab_size} but the vocabulary has {k} tokens")
        self.cfg, self.vocab = cfg, vocab
        h, fb = cfg.hidden_dim, cfg.num_freq_bands
        box = vocab.contour[:, :, -1].reshape(NUM_VOCAB_TYPES, k, 8).float()
        self.register_buffer("token_box", box, persistent=False)  # final box of each token
        # map encoder
        self.map_token_emb = MLPEmbedding(2 * cfg.map_shape_points, h)
        self.map_point_type_emb = nn.Embedding(NUM_POINT_TYPES, h)
        self.map_polygon_emb = nn.Embedding(NUM_POLYGON_CLASSES, h)
        self.map_light_emb = nn.Embedding(NUM_LIGHT_CLASSES, h)
        self.map_rel_emb = FourierEmbedding(3, h, fb)
        self.map_layers = nn.ModuleList(self._attn(bipartite=False) for _ in range(cfg.num_map_layers))
        # agent inputs
        self.token_emb = nn.ModuleList(MLPEmbedding(8, h) for _ in range(NUM_VOCAB_TYPES))
        self.kind_emb = nn.Embedding(NUM_AGENT_KINDS, h)
        self.shape_emb = MLPLayer(3, h, h)
        self.motion_emb = FourierEmbedding(2, h, fb)
        self.fusion = MLPEmbedding(2 * h, h)
        self.t_rel_emb = FourierEmbedding(4, h, fb)
        self.pl2a_rel_emb = FourierEmbedding(3, h, fb)
        self.a2a_rel_emb = FourierEmbedding(3, h, fb)
        n = cfg.num_agent_layers
        self.t_layers = nn.ModuleList(self._attn(bipartite=False) for _ in range(n))
        self.pl2a_layers = nn.ModuleList(self._attn(bipartite=True) for _ in range(n))
        self.a2a_layers = nn.ModuleList(self._attn(bipartite=False) for _ in range(n))
        self.goal_emb = FourierEmbedding(2, h, fb) if cfg.use_goal else None
        self.head = MLPLayer(h, h, k)
        self.apply(init_weights)

    @property
    def dtype(self) -> torch.dtype:
        """Compute dtype of the network (float32, or e.g. bfloat16 for a ``cast`` copy)."""
        return self.head[-1].weight.dtype

    def cast(self, dtype: torch.dtype) -> SmartPolicy:
        """A copy of this policy computing in ``dtype`` (torch.bfloat16: AMX / tensor-core matmuls,
        2-4x faster rollouts). Geometry stays float32 (poses, neighbour search, edge features) and so
        do the learnable Fourier frequencies; logits come out float32. For inference: the copy shares
        nothing with this policy (cast again after an update)."""
        if dtype == self.dtype:
            return self
        out = copy.deepcopy(self).to(dtype)
        for mod_out, mod in zip(out.modules(), self.modules()):
            if isinstance(mod, FourierEmbedding):
                mod_out.freqs.weight.data = mod.freqs.weight.data.clone()
        return out

    def with_edge_tables(self, size: int) -> SmartPolicy:
        """This policy reading its radius-bounded edge embeddings from lookup tables of ``size`` points
        (``ModelConfig.edge_table_size``; 0 = exact evaluation, AUTO_TABLE = verified tables): a view
        that shares every parameter (updates show through), for fast inference. On a trained nano,
        1024 points change the teacher-forced token probabilities by at most ~3e-5 (docs/model.md)."""
        if size == self.cfg.edge_table_size:
            return self
        out = copy.copy(self)  # shallow: same submodules and parameters
        out.cfg = dataclasses.replace(self.cfg, edge_table_size=size)
        return out

    def prepare(self, scn: Any) -> PolicyInputs:
        """``build_inputs`` of a Scenario with this policy's vocabulary, on the policy's device."""
        from grbo.model.inputs import build_inputs

        dev = self.token_box.device
        return build_inputs(scn.to(dev), self.vocab).to(dev)

    def _attn(self, *, bipartite: bool) -> GatedAttention:
        c = self.cfg
        return GatedAttention(c.hidden_dim, c.num_heads, c.head_dim, c.dropout, bipartite=bipartite)

    # ---- map encoder ------------------------------------------------------------------------
    def encode_map(self, inp: PolicyInputs, *, decoding: bool = False, need: Tensor | None = None,
                   frame: MapFrame | None = None) -> MapEncoding:
        """Encode the map segments of B scenes once: -> MapEncoding with feat [B, S, h]. ``decoding``:
        the encoding serves incremental decoding (``begin`` / ``step``), whose map-to-agent searches
        then read per-cell candidate lists (``build_grid``: built once, read at every step).
        ``need`` [B, S] bool: the only segments whose features will be read (``teacher_context``
        passes those its agent slots' map neighbours name). The
        map layers then run for what those depend on and no more: the last layer for ``need``, each
        earlier one also for the map-map neighbours of the next one's queries; the features of
        ``need`` are exact, the other segments' come out zero. ``frame``: this ``map_frame``."""
        c = self.cfg
        frame = frame if frame is not None else self.map_frame(inp, decoding=decoding)
        xy, valid, (shape, *cats) = frame.pose[..., :2], frame.valid, frame.attrs
        x = (self.map_token_emb(shape.to(self.dtype)) + self.map_point_type_emb(cats[0])
             + self.map_polygon_emb(cats[1]) + self.map_light_emb(cats[2]))
        idx, mask = search_neighbors(xy, xy, c.pl2pl_radius, c.pl2pl_max_neighbors, query_valid=valid,
                                     key_valid=valid, grid=maybe_grid(xy, valid, c.pl2pl_radius, lists=False),
                                     exclude_self=True)
        b, s, h = x.shape
        flat_idx, flat_mask = flat_key_rows(idx, s).reshape(b * s, -1), mask.reshape(b * s, -1)
        queries = [valid.reshape(-1)] * len(self.map_layers)  # per layer, first to last
        if need is not None:
            q = (need & valid).reshape(-1)
            queries = [q]
            for _ in range(len(self.map_layers) - 1):
                q = q | rows_read(flat_idx, flat_mask & q.unsqueeze(1), b * s)
                queries.insert(0, q)
            mask = mask & queries[0].view(b, s, 1)  # edges of the first layer's queries only
            flat_mask = mask.reshape(b * s, -1)
        src = gather_rows(frame.pose, idx)  # [B, S, n, 3]
        feat = edge_features(src, frame.pose.unsqueeze(2))
        rel = self._edge_embedding(self.map_rel_emb, feat, mask, self._edge_table("map"))
        rel = rel.with_pos(rel.pos.reshape(b * s, -1))
        rows, plans = torch.arange(b * s, device=idx.device), []
        for i, qv in enumerate(queries):
            same = i > 0 and (qv is queries[i - 1] or torch.equal(qv, queries[i - 1]))
            plans.append(plans[-1] if same else plan_buckets(rows, flat_idx, flat_mask, rel, qv, **self._indexed()))
        x = x.reshape(b * s, h)
        for layer, plan in zip(self.map_layers, plans):
            k, v = layer.project_source(x)
            x = attend(layer, x, k, v, plan, recompute=c.recompute_attention)
        x = masked_fill_rows(x.reshape(b, s, h), valid if need is None else valid & need)
        return MapEncoding(feat=x, pose=frame.pose, valid=valid, kv=self._map_kv(x), grid=frame.grid)

    def map_frame(self, inp: PolicyInputs, *, decoding: bool = False) -> MapFrame:
        """The map segments' geometry and attributes, and the grid of the map-to-agent search
        (``decoding``: per-cell candidate lists, see ``encode_map``), before any feature."""
        xy, heading, valid = inp.map_xy, inp.map_heading, inp.map_valid
        attrs = (inp.map_shape.flatten(-2), inp.map_point_type, inp.map_polygon, inp.map_light)
        if xy.shape[1] == 0:  # keep one (invalid) segment so that gathers have a key to point at
            b = xy.shape[0]
            xy, heading, valid = xy.new_zeros(b, 1, 2), heading.new_zeros(b, 1), valid.new_zeros(b, 1)
            attrs = tuple(t.new_zeros(b, 1, *t.shape[2:]) for t in attrs)
        pose = torch.cat([xy, heading.unsqueeze(-1)], -1)
        grid = maybe_grid(xy, valid, self.cfg.pl2a_radius, lists=decoding)
        return MapFrame(pose=pose, valid=valid, attrs=attrs, grid=grid)

    def _indexed(self) -> dict[str, Any]:
        """``plan_buckets`` options of this policy's inference path (head count, compute dtype)."""
        return {"heads": self.cfg.num_heads, "dtype": self.dtype}

    def _map_kv(self, feat: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Map-to-agent keys and values of every agent layer from map features [B, S, h]."""
        return [layer.project_source(feat) for layer in self.pl2a_layers]

    def token_table(self) -> Tensor:
        """[3, K, h] embedding of every token's final box, per vocabulary type."""
        return torch.stack([emb(self.token_box[i]) for i, emb in enumerate(self.token_emb)])

    # ---- teacher-forced ----------------------------------------------------------------------
    def forward(self, inp: PolicyInputs, map_enc: MapEncoding | None = None, group_size: int = 1,
                context: TeacherContext | None = None, rows: Tensor | None = None) -> Tensor:
        """Teacher-forced logits [R, A, T, K] over the T slots of ``inp`` (the output at slot s
        predicts slot s + 1). With ``group_size`` G, the R = B*G rows of ``inp`` are G rollouts
        of each of B scenes (rows b*G .. b*G+G-1, e.g. ``inputs.repeat_interleave(G).with_future``)
        and the map is encoded once per scene. ``map_enc`` reuses an encoding of the B scenes.
        ``context``: a ``teacher_context`` of the same ``inp`` (then map_enc / group_size are its own).
        ``rows`` [R, A, T] bool: only these outputs, as logits [M, K] in row-major order (a loss that
        reads few of them skips the vocabulary-wide head for the others)."""
        if context is None:
            context = self.teacher_context(inp, map_enc, group_size)
            map_enc = context.map_enc
        else:
            map_enc = dataclasses.replace(context.map_enc, kv=self._map_kv(context.map_enc.feat))

        def temporal_kv(layer_i: int, xs: Tensor) -> tuple[Tensor, Tensor]:
            return self.t_layers[layer_i].project_source(xs)

        x = self._layers(context.x, context.edges, temporal_kv, map_enc)
        return self._logits(x, inp.pose, inp.goal.unsqueeze(2), inp.goal_valid.unsqueeze(2), rows)

    def teacher_context(self, inp: PolicyInputs, map_enc: MapEncoding | None = None,
                        group_size: int = 1) -> TeacherContext:
        """Slot inputs, map encoding and edges of a teacher-forced pass over ``inp`` (see ``forward``)."""
        map_nb = None
        if map_enc is None:  # encode only the segments that these agent slots read (and what those need)
            map_in = inp if group_size == 1 else inp.every(group_size)
            frame = self.map_frame(map_in)
            map_nb = self._map_neighbors(inp.pose, inp.valid, frame.pose, frame.valid, frame.grid, group_size)
            need = rows_read(flat_key_rows(map_nb[0], frame.valid.shape[1]), map_nb[1], frame.valid.numel())
            map_enc = self.encode_map(map_in, need=need.view_as(frame.valid), frame=frame)
        x = self._slot_input(self.token_table(), inp.ttype.unsqueeze(-1), inp.token, inp.pose,
                             _prev_pose(inp.pose), self._agent_cat(inp))
        keep = self._keep(inp.valid)
        slots = torch.arange(inp.num_slots, device=x.device)
        t_edges = self._temporal_edges(inp.pose, keep, inp.pose, keep, slots)
        edges = self._edges(inp.pose, inp.valid, t_edges, map_enc, group_size, self._edge_tables(), map_nb)
        return TeacherContext(x=x, edges=edges, map_enc=map_enc, group_size=group_size)

    def context_frozen(self) -> bool:
        """True when no parameter of the context modules (all but ``LAYER_MODULES``) is trained."""
        return not any(p.requires_grad for name, mod in self.named_children() if name not in LAYER_MODULES
                       for p in mod.parameters())

    # ---- incremental -------------------------------------------------------------------------
    def begin(self, inp: PolicyInputs, group_size: int = 1, map_enc: MapEncoding | None = None, *,
              record: bool = False) -> tuple[Tensor, DecodeCache]:
        """Start G rollouts per scene from the two history slots.

        Returns logits [B*G, A, K] for slot 2 (rows b*G .. b*G+G-1 are scene b) and the cache.
        The map is encoded once per scene (or taken from ``map_enc``) and shared by its G rows.
        ``record``: keep every decoded slot's inputs and edges for ``recorded_context``.
        """
        map_enc = map_enc if map_enc is not None else self.encode_map(inp, decoding=True)
        n, a = inp.num_scenes, inp.num_agents
        inner, dev = self.cfg.inner_dim, inp.pose.device
        layers = self.cfg.num_agent_layers
        cache = DecodeCache(
            map_enc=map_enc, group_size=1, table=self.token_table(), ttype=inp.ttype,
            agent_cat=self._agent_cat(inp), goal=inp.goal, goal_valid=inp.goal_valid,
            pose=inp.pose.new_zeros(n, a, NUM_TOKEN_SLOTS, 3),
            keep=torch.zeros(n, a, NUM_TOKEN_SLOTS, dtype=torch.bool, device=dev),
            k_t=[inp.pose.new_zeros(n, a, NUM_TOKEN_SLOTS, inner, dtype=self.dtype) for _ in range(layers)],
            v_t=[inp.pose.new_zeros(n, a, NUM_TOKEN_SLOTS, inner, dtype=self.dtype) for _ in range(layers)],
            tables=self._edge_tables(),
            record=[] if record else None)
        # the history is the same for all G rollouts of a scene: decode it once, then copy
        logits = inp.pose.new_zeros(0)
        for s in range(NUM_HISTORY_SLOTS):
            logits = self.step(cache, inp.token[:, :, s], inp.pose[:, :, s], inp.valid[:, :, s])
        if group_size > 1:
            logits, cache = logits.repeat_interleave(group_size, 0), _expand_cache(cache, group_size)
        return logits, cache

    def step(self, cache: DecodeCache, token: Tensor, pose: Tensor, valid: Tensor) -> Tensor:
        """Append one slot: token [N, A] int64, pose [N, A, 3] (working frame, the pose at the
        token's end), valid [N, A] -> logits [N, A, K] predicting the next slot."""
        t = cache.t
        if t >= NUM_TOKEN_SLOTS:
            raise ValueError(f"step: all {NUM_TOKEN_SLOTS} slots are already decoded")
        cache.pose[:, :, t] = pose
        cache.keep[:, :, t] = self._keep(valid)
        prev = cache.pose[:, :, t - 1] if t > 0 else pose
        x = self._slot_input(cache.table, cache.ttype, token, pose, prev, cache.agent_cat.squeeze(2))
        x, pose_d, valid_d = x.unsqueeze(2), pose.unsqueeze(2), valid.unsqueeze(2)
        slot = torch.tensor([t], device=x.device)
        t_edges = self._temporal_edges(pose_d, cache.keep[:, :, t:t + 1], cache.pose, cache.keep, slot)

        def temporal_kv(layer_i: int, xs: Tensor) -> tuple[Tensor, Tensor]:
            k, v = self.t_layers[layer_i].project_source(xs)  # [N, A, 1, inner]
            cache.k_t[layer_i][:, :, t] = k[:, :, 0]
            cache.v_t[layer_i][:, :, t] = v[:, :, 0]
            return cache.k_t[layer_i], cache.v_t[layer_i]

        edges = self._edges(pose_d, valid_d, t_edges, cache.map_enc, cache.group_size, cache.tables or {})
        if cache.record is not None:
            cache.record.append(StepRecord(x=x, edges=edges, group_size=cache.group_size))
        x = self._layers(x, edges, temporal_kv, cache.map_enc)
        cache.t = t + 1
        return self._logits(x, pose_d, cache.goal.unsqueeze(2), cache.goal_valid.unsqueeze(2)).squeeze(2)

    @staticmethod
    def recorded_context(cache: DecodeCache) -> TeacherContext:
        """The TeacherContext of the slots decoded so far (``begin(..., record=True)``): what
        ``teacher_context`` of the same tokens and poses gives, without recomputing it."""
        return context_from_record(cache)

    # ---- shared pieces -------------------------------------------------------------------------
    def _agent_cat(self, inp: PolicyInputs) -> Tensor:
        """[B, A, 1, h] kind + real-shape embedding, added inside the motion embedding."""
        return (self.kind_emb(inp.kind) + self.shape_emb(inp.size.to(self.dtype))).unsqueeze(2)

    def _keep(self, valid: Tensor) -> Tensor:
        """Training-time history dropping of (agent, slot) from the temporal graph."""
        p = self.cfg.hist_drop_prob
        if not self.training or p <= 0:
            return valid
        return valid & (torch.rand(valid.shape, device=valid.device) >= p)

    def _slot_input(self, table: Tensor, ttype: Tensor, token: Tensor, pose: Tensor, prev: Tensor,
                    agent_cat: Tensor) -> Tensor:
        """Per (agent, slot) input: fuse(token embedding, motion embedding). token [..], pose and
        prev [.., 3], ttype broadcastable to token, agent_cat broadcastable to [.., h] -> [.., h]."""
        ttype = ttype.expand_as(token)
        tok = table[ttype, token.clamp(0, table.shape[1] - 1)]
        motion = pose[..., :2] - prev[..., :2]
        c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
        along = motion[..., 0] * c + motion[..., 1] * s
        across = motion[..., 1] * c - motion[..., 0] * s
        feat = torch.stack([torch.sqrt(motion.square().sum(-1)), torch.atan2(across, along)], -1)
        return self.fusion(torch.cat([tok, self.motion_emb(feat, [agent_cat])], -1))

    def _temporal_edges(self, pose_dst: Tensor, keep_dst: Tensor, pose_all: Tensor, keep_all: Tensor,
                        slots: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Causal edges from slots s-1 .. s-span of the same agent to each dst slot s.

        pose_dst [R, A, T, 3], keep_dst [R, A, T], pose_all / keep_all over all slots [R, A, T', ...],
        slots [T] absolute slot index of each dst. -> (src [T, span], mask [R, A, T, span],
        feat [R, A, T, span, 4] edge features)."""
        offs = torch.arange(1, self.cfg.span_slots + 1, device=slots.device)
        src = slots.unsqueeze(1) - offs  # [T, span]
        ok = src >= 0
        src = src.clamp(min=0)
        mask = keep_dst.unsqueeze(-1) & keep_all[:, :, src] & ok
        ps = pose_all[:, :, src]  # [R, A, T, span, 3]
        feat = edge_features(ps, pose_dst.unsqueeze(-2))
        gap = (-offs).to(feat.dtype).expand(feat.shape[:-1]).unsqueeze(-1)
        return src, mask, torch.cat([feat, gap], -1)

    def _edge_tables(self) -> dict[str, FourierTable | VerifiedTable | None]:
        """The agent edges' tables ("pl2a", "a2a"; "t" for the temporal edges with verified tables)."""
        out = {"pl2a": self._edge_table("pl2a"), "a2a": self._edge_table("a2a")}
        if self.cfg.edge_table_size == AUTO_TABLE:
            out["t"] = self._edge_table("t")
        return out

    def _edge_table(self, name: str) -> FourierTable | VerifiedTable | None:
        """Lookup table of an edge embedding ("map", "pl2a", "a2a", "t") over its input ranges
        (distance [0, radius] m, angles [-pi, pi]; temporal edges: distance [0, TEMPORAL_TABLE_METRES]
        and slot gaps -span .. -1, edges outside are embedded exactly): a FourierTable of
        cfg.edge_table_size points, a VerifiedTable (AUTO_TABLE; built or not once the edge count is
        known), or None for exact evaluation (0)."""
        c = self.cfg
        if c.edge_table_size == 0:
            return None
        if name == "t":
            emb = self.t_rel_emb
            lo = [0.0, -math.pi, -math.pi, -float(c.span_slots)]
            hi = [TEMPORAL_TABLE_METRES, math.pi, math.pi, -1.0]
        else:
            emb, radius = {"map": (self.map_rel_emb, c.pl2pl_radius), "pl2a": (self.pl2a_rel_emb, c.pl2a_radius),
                           "a2a": (self.a2a_rel_emb, c.a2a_radius)}[name]
            lo, hi = [0.0, -math.pi, -math.pi], [radius, math.pi, math.pi]
        if c.edge_table_size == AUTO_TABLE:
            return VerifiedTable(emb, lo, hi)
        return emb.tabulate(lo, hi, c.edge_table_size)

    def _edge_embedding(self, emb: FourierEmbedding, feat: Tensor, mask: Tensor,
                        table: FourierTable | VerifiedTable | None = None) -> RelTable:
        """Normalised relative embedding of the real edges: feat [..., n, D], mask [..., n] -> a
        RelTable (pos [..., n]); padding columns are not embedded. With ``cfg.recompute_edges``
        training recomputes the embedding MLPs in backward (``recompute.embed_edges``: same values,
        far less memory)."""
        from grbo.model.recompute import embed_edges

        real = feat[mask]  # [E, D]
        if real.shape[0] == 0:
            real = feat.new_zeros(1, feat.shape[-1])
        if isinstance(table, VerifiedTable):
            table = table.resolve(real.shape[0])
        inside = None if table is None else table.covers(real)
        if inside is not None and not bool(inside.all()):  # edges outside the table's range: exact
            rows = real.new_empty(real.shape[0], emb.hidden_dim, dtype=self.dtype)
            rows[inside] = embed_edges(emb, real[inside], table, recompute=self.cfg.recompute_edges)
            rows[~inside] = embed_edges(emb, real[~inside], None, recompute=self.cfg.recompute_edges)
        else:
            rows = embed_edges(emb, real, table, recompute=self.cfg.recompute_edges)
        return RelTable(rows, real_edge_positions(mask))

    def _map_neighbors(self, pose: Tensor, valid: Tensor, map_pose: Tensor, map_valid: Tensor, grid: Any,
                       group_size: int) -> tuple[Tensor, Tensor]:
        """Map segments of R rows of agent slots (pose [R, A, T, 3], valid [R, A, T], rows of one scene
        contiguous): the queries of scene b are all its rows' slots, its keys map_pose [b, S, 3]
        (map_valid [b, S], ``grid`` of the map-to-agent search) -> m_idx, m_mask [b, G*A*T, n]."""
        c = self.cfg
        b = valid.shape[0] // group_size
        return search_neighbors(pose.reshape(b, -1, 3)[..., :2], map_pose[..., :2], c.pl2a_radius,
                                c.pl2a_max_neighbors, query_valid=valid.reshape(b, -1), key_valid=map_valid,
                                grid=grid)

    def _edges(self, pose: Tensor, valid: Tensor, t_edges: tuple[Tensor, Tensor, Tensor], map_enc: MapEncoding,
               group_size: int, tables: dict[str, FourierTable | VerifiedTable | None],
               map_nb: tuple[Tensor, Tensor] | None = None) -> Edges:
        """Neighbourhoods and relative embeddings of R rows of agent slots: pose [R, A, T, 3],
        valid [R, A, T] (rows of one scene contiguous, R = b * group_size), ``t_edges`` from
        ``_temporal_edges``; ``tables`` optional "pl2a" / "a2a" edge tables; ``map_nb`` the
        ``_map_neighbors`` of these slots when already searched."""
        c = self.cfg
        r, a, t = valid.shape
        b = r // group_size
        # map -> agent: queries of scene b are all its rows' agent slots, keys its map segments
        q_pose = pose.reshape(b, -1, 3)
        m_idx, m_mask = map_nb if map_nb is not None else self._map_neighbors(
            pose, valid, map_enc.pose, map_enc.valid, map_enc.grid, group_size)
        src = gather_rows(map_enc.pose, m_idx)
        m_feat = edge_features(src, q_pose.unsqueeze(-2))
        # agent <-> agent at the same slot and rollout row
        a_pose = pose.transpose(1, 2).reshape(r * t, a, 3)
        a_valid = valid.transpose(1, 2).reshape(r * t, a)
        a_idx, a_mask = radius_neighbors(a_pose[..., :2], a_pose[..., :2], c.a2a_radius, c.a2a_max_neighbors,
                                         query_valid=a_valid, key_valid=a_valid, exclude_self=True)
        src = gather_rows(a_pose, a_idx)
        a_feat = edge_features(src, a_pose.unsqueeze(-2))
        t_src, t_mask, t_feat = t_edges
        return Edges(valid=valid, t_src=t_src, t_mask=t_mask,
                     t_rel=self._edge_embedding(self.t_rel_emb, t_feat, t_mask, tables.get("t")),
                     m_idx=m_idx, m_mask=m_mask,
                     m_rel=self._edge_embedding(self.pl2a_rel_emb, m_feat, m_mask, tables.get("pl2a")),
                     a_idx=a_idx, a_mask=a_mask,
                     a_rel=self._edge_embedding(self.a2a_rel_emb, a_feat, a_mask, tables.get("a2a")))

    def _layers(self, x: Tensor, e: Edges, temporal_kv: Any, map_enc: MapEncoding) -> Tensor:
        """All agent layers over the valid agent slots (``grbo.model.packed``). x [R, A, T, h]
        (R = b * G rows, rows of one scene contiguous); ``temporal_kv(layer, x)`` gives the
        temporal key / value tables [R, A, T', inner] (T' slots that ``e.t_src`` indexes).
        -> [R, A, T, h] (invalid slots keep their input)."""
        r, a, t, h = x.shape
        plans: list[list[Bucket]] = []
        x = x.reshape(-1, h)
        recompute = self.cfg.recompute_attention
        for i in range(self.cfg.num_agent_layers):
            k, v = temporal_kv(i, x.view(r, a, t, h))
            plans = plans or self._agent_buckets(e, map_enc, r, a, t, k.shape[2], self._indexed())
            x = attend(self.t_layers[i], x, k.reshape(-1, k.shape[-1]), v.reshape(-1, v.shape[-1]), plans[0],
                       recompute=recompute)
            km, vm = map_enc.kv[i]
            x = attend(self.pl2a_layers[i], x, km.reshape(-1, km.shape[-1]), vm.reshape(-1, vm.shape[-1]), plans[1],
                       recompute=recompute)
            k, v = self.a2a_layers[i].project_source(x)
            x = attend(self.a2a_layers[i], x, k, v, plans[2], recompute=recompute)
        return x.view(r, a, t, h)

    @staticmethod
    def _agent_buckets(e: Edges, map_enc: MapEncoding, r: int, a: int, t: int, t_keys: int,
                       fast: dict[str, Any]) -> list[list[Bucket]]:
        """Packed temporal, map-agent and agent-agent neighbourhoods of the valid agent slots, over the
        flat slot order (r, a, t): keys are rows of the flat temporal table [R*A*T', inner], of the
        flat map table [b*S, inner] and of the flat slots themselves (``fast``: ``plan_buckets``
        options of the inference path)."""
        dev, q = e.valid.device, r * a * t
        rows, valid = torch.arange(q, device=dev), e.valid.reshape(-1)
        span = e.t_src.shape[1]
        t_idx = (torch.arange(r * a, device=dev).view(-1, 1, 1) * t_keys + e.t_src).reshape(q, span)
        t_rel = e.t_rel.with_pos(e.t_rel.pos.reshape(q, span))
        temporal = plan_buckets(rows, t_idx, e.t_mask.reshape(q, span), t_rel, valid, **fast)
        s = map_enc.pose.shape[1]
        m_idx = flat_key_rows(e.m_idx, s).reshape(q, -1)
        m_rel = e.m_rel.with_pos(e.m_rel.pos.reshape(q, -1))
        to_map = plan_buckets(rows, m_idx, e.m_mask.reshape(q, -1), m_rel, valid, **fast)
        # agent-agent queries are ordered (r, t, a); their rows and keys in the (r, a, t) order
        rt = torch.arange(r * t, device=dev)
        base = (rt // t) * (a * t) + rt % t  # [R*T] row of agent 0 at (r, t)
        a_rows = (base.unsqueeze(1) + torch.arange(a, device=dev) * t).reshape(q)
        a_idx = (base.view(-1, 1, 1) + e.a_idx * t).reshape(q, -1)
        a_rel = e.a_rel.with_pos(e.a_rel.pos.reshape(q, -1))
        agents = plan_buckets(a_rows, a_idx, e.a_mask.reshape(q, -1), a_rel, valid.index_select(0, a_rows), **fast)
        return [temporal, to_map, agents]

    def _logits(self, x: Tensor, pose: Tensor, goal: Tensor, goal_valid: Tensor, rows: Tensor | None = None) -> Tensor:
        """x [R, A, T, h] -> logits [R, A, T, K] (or [M, K] of the ``rows`` [R, A, T] marked); the goal
        embedding (if enabled) is added first. goal [R, A, 1, 2] working frame, goal_valid [R, A, 1]."""
        if self.goal_emb is not None:
            rel = relative_pose_features(goal, pose[..., 2], pose[..., :2], pose[..., 2])[..., :2]
            x = x + masked_fill_rows(self.goal_emb(rel), goal_valid.expand(rel.shape[:-1]))
        return self.head(x if rows is None else x[rows]).float()


def _expand_cache(cache: DecodeCache, g: int) -> DecodeCache:
    """The cache of B rows as B*G rows (each row g times in a row); the map stays per scene."""
    rep = lambda t: t.repeat_interleave(g, 0)  # noqa: E731
    return DecodeCache(
        map_enc=cache.map_enc, group_size=cache.group_size * g, table=cache.table, ttype=rep(cache.ttype),
        agent_cat=rep(cache.agent_cat), goal=rep(cache.goal), goal_valid=rep(cache.goal_valid),
        pose=rep(cache.pose), keep=rep(cache.keep), k_t=[rep(k) for k in cache.k_t],
        v_t=[rep(v) for v in cache.v_t], t=cache.t, tables=cache.tables,
        record=None if cache.record is None else [expand_record(r, g) for r in cache.record])


def _prev_pose(pose: Tensor) -> Tensor:
    """Pose of the previous slot, [B, A, T, 3] (slot 0 uses itself: zero motion)."""
    return torch.cat([pose[:, :, :1], pose[:, :, :-1]], 2)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
