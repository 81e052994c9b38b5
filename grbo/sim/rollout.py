"""The one rollout engine: B scenes x G rollouts x A agents x 16 token steps in one batched loop.

The only Python loop is over token steps; agents and rollouts are tensor dimensions. The engine
knows nothing of the model beyond this duck-typed protocol of the policy:

- ``policy.vocab``: the motion vocabulary (``traj [3, K, 6, 3]``: x, y, heading at 0 .. 0.5 s in
  the token-start frame);
- ``policy.prepare(scn) -> inputs`` with ``pose [B, A, 18, 3]``, ``token``, ``valid``, ``ttype``,
  ``sim_mask``, ``agent_mask``, ``gt_pose``, ``gt_valid`` in a working frame, and
  ``to_working`` / ``to_scene`` (rigid frame maps);
- ``policy.begin(inputs, G, map_enc) -> (logits [B*G, A, K], cache)`` and
  ``policy.step(cache, token [B*G, A], pose [B*G, A, 3], valid [B*G, A]) -> logits``.

Sampled tokens advance each agent by the token's motion from its current (tokenized) pose;
agents not valid at step 10 stay put with ``token_valid`` False (WOSAC: no spawning). Agents
that can influence nothing (not simulated and no valid history slot) are left out of decoding
altogether, so a scene's cost grows with its relevant agents, not with its padded width.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from grbo.constants import (
    AUTO_TABLE,
    CANONICAL_BOX,
    NUM_FUTURE_TOKENS,
    NUM_HISTORY_SLOTS,
    NUM_TOKEN_TYPES,
    STEPS_PER_TOKEN,
    is_edge_table_size,
)
from grbo.data.agent_rows import agents_first, put_agent_rows, take_agent_rows
from grbo.data.scenario import Scenario
from grbo.geometry import rotate, wrap_angle
from grbo.hardware import warn_if_slow_bf16
from grbo.sampling.base import Sampler, StepContext, bind

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}  # compute dtype of the network in rollouts


@dataclass(frozen=True)
class Rollout:
    """G rollouts per scene, contiguous: rows b*G .. b*G+G-1 come from scene b. Poses are
    (x, y, heading) in the scene frame unless named ``*_work`` (the policy's working frame)."""

    tokens: Tensor  # [B*G, A, 16] int64 sampled token per step (0 where not token_valid)
    logp: Tensor | None  # [B*G, A, 16] float32 log-prob of the token under the policy's full softmax
    entropy: Tensor | None  # [B*G, A, 16] float32 entropy (nats) of the full softmax (None: ``scores`` off)
    token_valid: Tensor  # [B*G, A, 16] bool, agent simulated (valid at step 10)
    pose: Tensor  # [B*G, A, 16, 3] pose at each token's end (steps 15, 20, ..., 90)
    traj: Tensor  # [B*G, A, 80, 3] 10 Hz poses at steps 11 .. 90
    pose_work: Tensor  # [B*G, A, 16, 3] ``pose`` in the working frame (for exact re-scoring)
    group_size: int
    inputs: Any  # the policy inputs of the B scenes (not expanded)
    scn: Scenario | None  # the B*G repeated scenes (None when run from inputs only)
    logits: Tensor | None = None  # [B*G, A, 16, K] when ``keep_logits``
    # with ``record_context``: the TeacherContext of slots 0..16 of the decoded agents ``agents``
    # [B*G, A'] (what re-scoring needs, see grbo.train.rollout_batch.scoring_view)
    context: Any = None
    agents: Tensor | None = None


class RolloutEngine:
    """Batched closed-loop unrolling of a token policy.

    with_grad: build the autograd graph through the rollout (default off: RL trainers re-score
    the sampled tokens teacher-forced). keep_logits: also return every step's logits.
    The policy's train/eval mode is the caller's choice (evaluate in eval mode).
    scores: compute ``logp`` and ``entropy`` (default); off (None in the Rollout) for pure simulation
    such as WOSAC export, which needs the trajectories only (a full log-softmax over the vocabulary
    per agent and step: ~5% of a real-scene rollout on a CPU).
    precision: "fp32" (default) or "bf16": the network computes in bfloat16 on a cast copy of the
    policy (``SmartPolicy.cast``; geometry and the returned log-probs stay float32), 1.5-2x faster
    on CPUs with AMX and on GPUs; the logits differ from fp32 by ~1e-2 (a different sample path).
    edge_table_size: how the policy's map-map, map-agent and agent-agent edge embeddings are read
    (``SmartPolicy.with_edge_tables``): AUTO_TABLE (-1, default) from lookup tables verified against
    the exact embedding (logits within ~1e-5 of their spread; exact evaluation where no table is that
    close; differentiable, as in training; a policy trained through fixed N-point tables keeps them);
    0 = exact; N > 0 = N-point tables, unchecked (1024 points: token probabilities within ~3e-5 of
    exact on a trained nano).
    """

    def __init__(self, *, with_grad: bool = False, keep_logits: bool = False,
                 num_steps: int = NUM_FUTURE_TOKENS, precision: str = "fp32", record_context: bool = False,
                 edge_table_size: int = AUTO_TABLE, scores: bool = True) -> None:
        if not 1 <= num_steps <= NUM_FUTURE_TOKENS:
            raise ValueError(f"num_steps={num_steps}: must be in 1..{NUM_FUTURE_TOKENS}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r}: choose one of {sorted(PRECISIONS)}")
        if with_grad and precision != "fp32":
            raise ValueError("with_grad rollouts run in fp32 (the policy's own parameters)")
        if not is_edge_table_size(edge_table_size):
            raise ValueError(f"edge_table_size={edge_table_size}: {AUTO_TABLE} (auto), 0 (exact) or >= 2 points")
        self.edge_table_size = edge_table_size
        self.with_grad, self.keep_logits, self.num_steps = with_grad, keep_logits, num_steps
        self.precision, self.scores = precision, scores
        # keep the teacher-forcing context of the decoded slots (fp32 only: re-scoring is fp32)
        self.record_context = record_context and precision == "fp32" and not with_grad
        self._cast: tuple[tuple, Any] | None = None  # (key of the source policy, its cast copy)

    def rollout(self, policy: Any, scn: Scenario | None, sampler: Sampler | str, group_size: int = 1, *,
                gen: torch.Generator | None = None, inputs: Any = None, target: Tensor | str | None = None,
                target_valid: Tensor | None = None, map_enc: Any = None, **sampler_kw: Any) -> Rollout:
        """Unroll G = ``group_size`` rollouts of every scene.

        sampler: a ``SAMPLERS`` name or function; ``sampler_kw`` are its options (k, temperature..).
        gen: generator for all randomness of sampling (same seed -> same rollout).
        inputs: prepared policy inputs (default ``policy.prepare(scn)``).
        target: per-step poses for CAT-K / Warm-K samplers: ``"log"`` (the logged pose at each
        token end) or a scene-frame tensor [B*G, A, 16, 3] with ``target_valid`` [B*G, A, 16].
        map_enc: a cached ``policy.encode_map(inputs, decoding=True)`` of the same scenes.
        """
        if group_size < 1:
            raise ValueError(f"group_size={group_size}: must be >= 1")
        if inputs is None:
            if scn is None:
                raise ValueError("rollout: give scn or inputs")
            inputs = policy.prepare(scn)
        fn = bind(sampler, **sampler_kw)
        policy, map_enc = self._in_precision(policy, map_enc)
        g = group_size
        tgt, tgt_valid = self._targets(inputs, g, target, target_valid)
        idx = _relevant_agents(inputs)  # [B, A'] agents that can matter; the rest stay put
        sub = inputs.take_agents(idx)
        rows = idx.repeat_interleave(g, 0)  # [B*G, A']
        if tgt is not None:
            tgt, tgt_valid = take_agent_rows(tgt, rows), take_agent_rows(tgt_valid, rows)
        with torch.set_grad_enabled(self.with_grad):
            out = self._unroll(policy, sub, fn, g, gen, tgt, tgt_valid, map_enc)
        context = out.pop("context", None)
        full = _static_outputs(inputs, g, self.num_steps, out)
        for key, val in out.items():
            if val is not None:
                full[key] = put_agent_rows(full[key], rows, val)
        full["pose"] = inputs.to_scene(full["pose_work"])
        full["traj"] = inputs.to_scene(full.pop("traj_work"))
        scn_g = scn.repeat_interleave(g) if scn is not None else None
        return Rollout(**full, group_size=g, inputs=inputs, scn=scn_g, context=context,
                       agents=rows if context is not None else None)

    def _in_precision(self, policy: Any, map_enc: Any) -> tuple[Any, Any]:
        """The policy (and a cached map encoding) in the engine's precision, reading its edge
        embeddings as ``edge_table_size`` says; the cast copy is kept while the source policy's
        parameters are unchanged (same tensors, same versions)."""
        dtype = PRECISIONS[self.precision]
        if dtype != torch.float32 and hasattr(policy, "cast"):
            params = list(policy.parameters())
            key = (id(policy), tuple(p.data_ptr() for p in params[:4]), sum(p._version for p in params))
            if self._cast is None or self._cast[0] != key:
                warn_if_slow_bf16(params[0].device, "rollouts")
                self._cast = (key, policy.cast(dtype).train(policy.training))
            policy = self._cast[1]
            if map_enc is not None and map_enc.feat.dtype != dtype:
                map_enc = map_enc.to_dtype(dtype)
        if hasattr(policy, "with_edge_tables"):
            size = self.edge_table_size
            if size == AUTO_TABLE and policy.cfg.edge_table_size > 0:
                size = policy.cfg.edge_table_size  # trained through fixed tables: they are its embedding
            policy = policy.with_edge_tables(size)
        return policy, map_enc

    def _targets(self, inp: Any, g: int, target: Tensor | str | None,
                 valid: Tensor | None) -> tuple[Tensor | None, Tensor | None]:
        """Targets in the working frame, [B*G, A, 16, 3] and [B*G, A, 16]."""
        if target is None:
            return None, None
        h = NUM_HISTORY_SLOTS
        if isinstance(target, str):
            if target != "log":
                raise ValueError(f"target={target!r}: use 'log', a tensor or None")
            t = inp.gt_pose[:, :, h:].repeat_interleave(g, 0)
            return t, inp.gt_valid[:, :, h:].repeat_interleave(g, 0)
        n, a = inp.num_scenes * g, inp.num_agents
        if target.shape[:2] != (n, a) or target.shape[-1] != 3:
            raise ValueError(f"target shape {tuple(target.shape)}: expected [{n}, {a}, 16, 3]")
        if valid is None:
            valid = torch.ones(target.shape[:-1], dtype=torch.bool, device=target.device)
        return inp.to_working(target), valid

    def _unroll(self, policy: Any, inp: Any, sampler: Sampler, g: int, gen: torch.Generator | None,
                target: Tensor | None, target_valid: Tensor | None, map_enc: Any) -> dict[str, Any]:
        rep = (lambda t: t.repeat_interleave(g, 0)) if g > 1 else (lambda t: t)
        record = self.record_context and self.num_steps == NUM_FUTURE_TOKENS and hasattr(policy, "recorded_context")
        logits, cache = policy.begin(inp, g, map_enc, record=True) if record else policy.begin(inp, g, map_enc)
        n, a, k = logits.shape
        dev = logits.device
        traj_tab = policy.vocab.traj.to(device=dev, dtype=inp.pose.dtype)  # [3, K, 6, 3]
        ttype = rep(inp.ttype)
        active = rep(inp.sim_mask & inp.agent_mask)
        box = torch.tensor([CANONICAL_BOX[i] for i in range(NUM_TOKEN_TYPES)], device=dev)[ttype]
        pose = rep(inp.pose[:, :, NUM_HISTORY_SLOTS - 1])
        keys = ("tokens", "logp", "entropy", "pose_work", "traj", "logits")
        rec: dict[str, list[Tensor]] = {key: [] for key in keys}
        for s in range(self.num_steps):
            flat_pose, flat_type = pose.reshape(-1, 3), ttype.reshape(-1)
            ctx = StepContext(
                step=s, pose=flat_pose, ttype=flat_type, box=box.reshape(-1, 2), active=active.reshape(-1),
                target=None if target is None else target[:, :, s].reshape(-1, 3),
                target_valid=None if target_valid is None else target_valid[:, :, s].reshape(-1),
                end_pose_fn=lambda ids, p=flat_pose, tt=flat_type: end_poses(p, tt, ids, traj_tab))
            ids = sampler(logits.reshape(n * a, k), ctx, gen).reshape(n, a)
            ids = torch.where(active, ids, torch.zeros_like(ids))
            if self.scores:
                logp_all = torch.log_softmax(logits.float(), -1)
                rec["logp"].append(logp_all.gather(-1, ids.unsqueeze(-1)).squeeze(-1) * active)
                rec["entropy"].append(-(logp_all.exp() * logp_all).sum(-1) * active)
            steps = advance(pose, ttype, ids, traj_tab)  # [N, A, 5, 3]
            steps = torch.where(active[..., None, None], steps, pose.unsqueeze(2).expand_as(steps))
            pose = steps[:, :, -1]
            for key, val in (("tokens", ids), ("pose_work", pose), ("traj", steps)):
                rec[key].append(val)
            if self.keep_logits:
                rec["logits"].append(logits)
            if s + 1 < self.num_steps:
                logits = policy.step(cache, ids, pose, active)
        scored = self.scores
        return dict(tokens=torch.stack(rec["tokens"], 2), logp=torch.stack(rec["logp"], 2) if scored else None,
                    entropy=torch.stack(rec["entropy"], 2) if scored else None,
                    token_valid=active.unsqueeze(-1).expand(-1, -1, self.num_steps).clone(),
                    pose_work=torch.stack(rec["pose_work"], 2), traj_work=torch.cat(rec["traj"], 2),
                    logits=torch.stack(rec["logits"], 2) if self.keep_logits else None,
                    context=policy.recorded_context(cache) if record else None)


def _relevant_agents(inp: Any) -> Tensor:
    """[B, A'] indices of the agents that are simulated or have a valid history slot (only they
    can influence anything), first in their original order, padded with other agents."""
    return agents_first((inp.sim_mask | inp.valid[:, :, :NUM_HISTORY_SLOTS].any(-1)) & inp.agent_mask)


def _static_outputs(inp: Any, g: int, steps: int, like: dict[str, Any]) -> dict[str, Any]:
    """Outputs of agents left out of decoding: no tokens, standing at their step-10 pose."""
    n, a = inp.num_scenes * g, inp.num_agents
    pose = inp.pose[:, :, NUM_HISTORY_SLOTS - 1].repeat_interleave(g, 0)  # [N, A, 3]
    tok = like["tokens"]
    scores = {key: None if like[key] is None else like[key].new_zeros(n, a, steps) for key in ("logp", "entropy")}
    out: dict[str, Any] = dict(
        tokens=tok.new_zeros(n, a, steps), **scores,
        token_valid=torch.zeros(n, a, steps, dtype=torch.bool, device=tok.device),
        pose_work=pose.unsqueeze(2).expand(-1, -1, steps, -1).contiguous(),
        traj_work=pose.unsqueeze(2).expand(-1, -1, steps * STEPS_PER_TOKEN, -1).contiguous(), logits=None)
    if like.get("logits") is not None:
        out["logits"] = like["logits"].new_zeros(n, a, steps, like["logits"].shape[-1])
    return out


def advance(pose: Tensor, ttype: Tensor, token: Tensor, traj: Tensor) -> Tensor:
    """Apply tokens: pose [..., 3], ttype and token [...] int64, traj [3, K, 6, 3] (token-start
    frame) -> the token's 5 next 10 Hz poses [..., 5, 3] in pose's frame (the last is the new pose)."""
    local = traj[ttype, token, 1:]  # [..., 5, 3]
    return _compose(pose.unsqueeze(-2), local)


def end_poses(pose: Tensor, ttype: Tensor, ids: Tensor, traj: Tensor) -> Tensor:
    """Where candidate tokens end: pose [N, 3], ttype [N], ids [N, k] -> [N, k, 3]."""
    local = traj[ttype.unsqueeze(-1), ids, -1]  # [N, k, 3]
    return _compose(pose.unsqueeze(-2), local)


def _compose(origin: Tensor, local: Tensor) -> Tensor:
    """Poses ``local`` [..., 3] given in the frame of ``origin`` [..., 3] -> origin's frame."""
    xy = rotate(local[..., :2], origin[..., 2:3].squeeze(-1)) + origin[..., :2]
    return torch.cat([xy, wrap_angle(origin[..., 2:] + local[..., 2:])], -1)
