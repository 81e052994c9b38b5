"""Shared pieces of the post-training methods: rollouts from the one engine, rewards, teacher-forced
re-scoring of sampled tokens, and rollout diagnostics.

Re-scoring: the policy being trained scores the tokens a rollout sampled *teacher-forced on the
rolled-out states* (``PolicyInputs.with_future``: history slots from the log, slots 2..17 the
sampled tokens at their rolled-out poses), so one batched forward gives, with gradients, the
log-probabilities of all 16 sampled tokens of every agent. The output at slot s predicts slot
s + 1, so outputs 1..16 score the sampled slots 2..17. Shapes: R = B*G rollout rows, A agents,
T = 16 token steps, K vocabulary.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from grbo.constants import NUM_FUTURE_TOKENS, NUM_HISTORY_SLOTS, STEPS_PER_TOKEN
from grbo.data.agent_rows import agents_first, put_agent_rows, take_agent_rows
from grbo.train.rewards import RewardTerms, compute_rewards
from grbo.train.rl_losses import categorical_entropy

PRED = slice(NUM_HISTORY_SLOTS - 1, NUM_HISTORY_SLOTS - 1 + NUM_FUTURE_TOKENS)  # outputs 1..16


@dataclass
class Scored:
    """Log-probabilities of the sampled tokens under one policy. All [R, A, T]."""

    logp: Tensor  # float32 (with grad when scored with grad)
    entropy: Tensor  # float32 nats of the full next-token distribution (detached)


def repeat_map_encoding(enc: Any, g: int) -> Any:
    """A MapEncoding of B scenes -> of B*G rows (each scene's encoding g times in a row)."""
    if g == 1:
        return enc
    rep = lambda t: t.repeat_interleave(g, 0)  # noqa: E731
    return dataclasses.replace(enc, feat=rep(enc.feat), pose=rep(enc.pose), valid=rep(enc.valid),
                               kv=[(rep(k), rep(v)) for k, v in enc.kv],
                               grid=enc.grid.repeat_interleave(g) if enc.grid is not None else None)


def future_inputs(ro: Any) -> Any:
    """Teacher-forcing inputs of the R = B*G rows of an engine ``Rollout``: history slots from the
    log, slots 2..17 the sampled tokens at their rolled-out poses (working frame, exact)."""
    g = ro.group_size
    rep = ro.inputs.repeat_interleave(g) if g > 1 else ro.inputs
    return rep.with_future(ro.tokens, ro.pose_work, ro.token_valid)


def score_tokens(policy: torch.nn.Module, inputs: Any, rollout_inputs: Any, tokens: Tensor, g: int,
                 *, logits_out: bool = False, context: Any = None) -> tuple[Scored, Tensor | None]:
    """Score the sampled ``tokens [R, A, 16]`` teacher-forced. ``inputs``: PolicyInputs of the B
    scenes (the map is encoded once per scene and shared by its G rows); ``rollout_inputs``: the
    R-row inputs from ``future_inputs``; ``context``: a ``shared_context`` of them (then the
    map encoding and edge embeddings are not recomputed). Returns (Scored, logits [R, A, 16, K] if asked)."""
    sub, idx = scoring_view(rollout_inputs)
    if context is not None:
        logits = policy(sub, context=context)[:, :, PRED].float()
    else:
        enc = repeat_map_encoding(policy.encode_map(inputs), g)
        logits = policy(sub, map_enc=enc)[:, :, PRED].float()  # [R, A', 16, K]
    logp_all = torch.log_softmax(logits, -1)
    tok = take_agent_rows(tokens, idx)
    logp = _scatter_agents(logp_all.gather(-1, tok.clamp(min=0).unsqueeze(-1)).squeeze(-1), idx, tokens.shape[1])
    with torch.no_grad():
        entropy = _scatter_agents(-(logp_all.exp() * logp_all).sum(-1), idx, tokens.shape[1])
    if logits_out:
        logits = _scatter_agents(logits, idx, tokens.shape[1])
    return Scored(logp=logp, entropy=entropy), (logits if logits_out else None)


def scoring_view(rollout_inputs: Any) -> tuple[Any, Tensor]:
    """What re-scoring needs of the R-row inputs: slots 0..16 (the output at slot 17 predicts
    nothing that was sampled, and by causality slot 17 changes no earlier output) and only the
    agents with a valid slot among them (the others are in no neighbourhood: they change nothing).
    -> (inputs [R, A', 17], agent indices [R, A'])."""
    t = NUM_HISTORY_SLOTS + NUM_FUTURE_TOKENS - 1
    cut = rollout_inputs.slots(t)
    idx = agents_first(cut.valid.any(-1) & cut.agent_mask)
    return cut.take_agents(idx), idx


def _scatter_agents(part: Tensor, idx: Tensor, num_agents: int) -> Tensor:
    """part [R, A', ...] at agent indices idx [R, A'] -> [R, A, ...] with zeros elsewhere."""
    return put_agent_rows(part.new_zeros(part.shape[0], num_agents, *part.shape[2:]), idx, part)


def shared_context(policy: torch.nn.Module, inputs: Any, rollout_inputs: Any, g: int, ro: Any = None) -> Any:
    """The ``TeacherContext`` of the rollout rows (eval mode, no grad) when the policy's context
    modules are frozen (the default of every method: map encoder and input embeddings), else None.
    Frozen, they equal the reference's (both start from the same checkpoint), so the reference and
    every PPO epoch re-use one context: the map encoder and the per-edge Fourier embeddings run
    once per batch instead of 1 + ppo_epochs times. A rollout ``ro`` drawn with
    ``RolloutEngine(record_context=True)`` brings its context along: then nothing is recomputed."""
    if not hasattr(policy, "context_frozen") or not policy.context_frozen():
        return None
    sub, idx = scoring_view(rollout_inputs)
    recorded = getattr(ro, "context", None)
    if recorded is not None and torch.equal(idx, ro.agents) and recorded.x.shape[2] == sub.num_slots:
        return recorded
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        ctx = policy.teacher_context(sub, repeat_map_encoding(policy.encode_map(inputs), g))
    policy.train(was_training)
    return ctx


def rollout_valid_10hz(token_valid: Tensor) -> Tensor:
    """[R, A, 16] token validity -> [R, A, 80] validity of the simulated 10 Hz steps."""
    return token_valid.unsqueeze(-1).expand(*token_valid.shape, STEPS_PER_TOKEN).flatten(-2)


@dataclass
class Collected:
    """Rollouts of one micro-batch with rewards and timings (everything detached)."""

    ro: Any  # the engine's Rollout
    terms: RewardTerms
    mask: Tensor  # [R, A, 16] sampled tokens that count (token valid & agent simulated)
    t_rollout: float
    t_reward: float


def collect_rollouts(engine: Any, policy: torch.nn.Module, scn: Any, sampler: Any, g: int,
                     gen: torch.Generator, reward_cfg: Any, **engine_kw: Any) -> Collected:
    """G rollouts per scene with the policy in eval mode (no dropout / history dropping), no grad,
    then the per-agent rewards of ``reward_cfg`` over the 80 simulated steps."""
    was_training = policy.training
    policy.eval()
    t0 = time.perf_counter()
    with torch.no_grad():
        ro = engine.rollout(policy, scn, sampler, g, gen=gen, **engine_kw)
        _sync(ro.tokens)
        t1 = time.perf_counter()
        valid = rollout_valid_10hz(ro.token_valid)
        terms = compute_rewards(ro.traj, valid, ro.scn, reward_cfg, g)
        _sync(terms.reward)
    t2 = time.perf_counter()
    policy.train(was_training)
    mask = ro.token_valid & terms.mask.unsqueeze(-1)
    return Collected(ro=ro, terms=terms, mask=mask, t_rollout=t1 - t0, t_reward=t2 - t1)


def _sync(t: Tensor) -> None:
    if t.is_cuda:
        torch.cuda.synchronize(t.device)


def rollout_stats(c: Collected, g: int, adv: Tensor | None, vocab_size: int) -> dict[str, float]:
    """Diagnostics of a micro-batch of rollouts (``_agents`` is the aggregation weight)."""
    terms, m = c.terms, c.terms.mask
    n = max(int(m.sum()), 1)
    rows = c.ro.tokens.shape[0]
    stats = {
        "_agents": float(n),
        "rollout/collision_rate": float(terms.collided.sum()) / n,
        "rollout/offroad_rate": float(terms.offroad.sum()) / n,
        "rollout/kinematic_penalty": float(terms.kinematic.sum()) / n,
        "rollout/reward_mean": float(terms.reward[m].sum()) / n,
        "rollout/steps_per_s": rows * NUM_FUTURE_TOKENS / max(c.t_rollout, 1e-9),
        "rollout/agent_steps_per_s": float(c.mask.sum()) * STEPS_PER_TOKEN / max(c.t_rollout, 1e-9),
        "time/rollout_s": c.t_rollout,
        "time/reward_s": c.t_reward,
    }
    ent = getattr(c.ro, "entropy", None)
    if ent is not None and bool(c.mask.any()):
        stats["rollout/entropy_norm"] = float(ent[c.mask].mean()) / math.log(vocab_size)
    if adv is not None:
        r = terms.reward.reshape(-1, g, terms.reward.shape[-1])  # [B, G, A]
        gm = m.reshape(-1, g, m.shape[-1]).any(1)  # [B, A] groups that exist
        zero_var = (r.amax(1) == r.amin(1)) & gm
        stats["adv/zero_var_groups"] = float(zero_var.sum()) / max(int(gm.sum()), 1)
        stats["adv/std"] = float(adv[m].std()) if n > 1 else 0.0
        stats["adv/abs_mean"] = float(adv[m].abs().mean())
    return stats


def entropy_norm(entropy: Tensor, mask: Tensor, vocab_size: int) -> float:
    """Mean entropy over the masked tokens divided by log |V| (in [0, 1])."""
    if not bool(mask.any()):
        return math.nan
    return float(entropy[mask].mean()) / math.log(vocab_size)


__all__ = ["Collected", "PRED", "Scored", "categorical_entropy", "collect_rollouts", "entropy_norm",
           "future_inputs", "repeat_map_encoding", "rollout_stats", "rollout_valid_10hz", "score_tokens",
           "scoring_view", "shared_context"]
