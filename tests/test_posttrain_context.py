"""A shared teacher-forcing context (``rollout_batch.shared_context``) gives the same log-probs and
gradients as scoring from scratch, and is only built when the context modules are frozen."""

from __future__ import annotations

import copy

import torch
from model_fixtures import small_config, synthetic_inputs, tiny_vocab

from grbo.model.policy import SmartPolicy
from grbo.sim.rollout import RolloutEngine
from grbo.train.grbo import default_freeze
from grbo.train.posttrain import freeze_modules
from grbo.train.rollout_batch import (
    PRED,
    future_inputs,
    repeat_map_encoding,
    score_tokens,
    scoring_view,
    shared_context,
)


def _setup():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(), vocab)
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=9, num_segments=60, num_padded=2)
    g = 3
    ro = RolloutEngine().rollout(policy.eval(), None, "top_k", g, inputs=inp, gen=torch.Generator().manual_seed(1), k=5)
    return policy, ro, g


def test_shared_context_scores_equal_fresh_scores_with_equal_gradients():
    policy, ro, g = _setup()
    ref = copy.deepcopy(policy).eval().requires_grad_(False)
    assert shared_context(policy, ro.inputs, future_inputs(ro), g) is None  # nothing frozen yet
    freeze_modules(policy, default_freeze(policy))
    assert policy.context_frozen()
    r_inputs = future_inputs(ro)
    ctx = shared_context(policy, ro.inputs, r_inputs, g)
    assert ctx is not None
    with torch.no_grad():
        # the reference is scored with the policy's context: same numbers as with its own
        a, _ = score_tokens(ref, ro.inputs, r_inputs, ro.tokens, g)
        b, _ = score_tokens(ref, ro.inputs, r_inputs, ro.tokens, g, context=ctx)
    assert torch.allclose(a.logp, b.logp, atol=1e-5)
    # policy scores and their gradients (after a change of the trainable layers)
    with torch.no_grad():
        policy.head[-1].weight.add_(0.05 * torch.randn_like(policy.head[-1].weight))
        policy.a2a_layers[0].to_q.weight.mul_(1.3)
    policy.eval()
    grads = []
    for c in (None, ctx):
        policy.zero_grad(set_to_none=True)
        s, _ = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g, context=c)
        s.logp[ro.token_valid].sum().backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
        logp = s.logp.detach()
        if c is None:
            fresh = logp
    assert torch.allclose(fresh, logp, atol=1e-5)
    assert set(grads[0]) == set(grads[1]) and len(grads[0]) > 10
    # equal up to float rounding: the shared map encoding comes from the inference path (rounding
    # ~1e-6), which can flip a ReLU whose input is ~1e-7 from zero and so move the gradients upstream
    # of it by ~1e-4-1e-3 relative; a stale or detached context is off by order 1
    for n in grads[0]:
        err = (grads[0][n] - grads[1][n]).norm() / grads[0][n].norm().clamp(min=1e-12)
        assert float(err) < 1e-2, (n, float(err))
    # the layers changed, so the policy's scores differ from the reference's: the context is not stale
    assert float((logp - b.logp)[ro.token_valid].abs().max()) > 1e-3


def test_scoring_view_drops_slot_17_and_idle_agents_without_changing_the_scores():
    policy, ro, g = _setup()
    policy.eval()
    r_inputs = future_inputs(ro)
    sub, idx = scoring_view(r_inputs)
    assert sub.num_slots == 17 and sub.num_agents < r_inputs.num_agents  # padded agents dropped
    with torch.no_grad():
        full = policy(r_inputs, map_enc=repeat_map_encoding(policy.encode_map(ro.inputs), g))[:, :, PRED]
        logp_full = torch.log_softmax(full, -1).gather(-1, ro.tokens.clamp(min=0).unsqueeze(-1)).squeeze(-1)
        scored, logits = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g, logits_out=True)
    v = ro.token_valid
    assert int(v.sum()) > 20
    assert torch.allclose(scored.logp[v], logp_full[v], atol=1e-5)
    assert torch.allclose(logits[v], full[v], atol=1e-5)


def test_context_recorded_by_the_engine_equals_the_teacher_forced_one():
    policy, _, g = _setup()
    freeze_modules(policy, default_freeze(policy))
    policy.eval()
    vocab = policy.vocab
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=9, num_segments=60, num_padded=2)
    ro = RolloutEngine(record_context=True).rollout(policy, None, "top_k", g, inputs=inp,
                                                    gen=torch.Generator().manual_seed(1), k=5)
    assert ro.context is not None and ro.context.x.shape[2] == 17
    r_inputs = future_inputs(ro)
    rec = shared_context(policy, ro.inputs, r_inputs, g, ro)
    assert rec is ro.context  # taken from the rollout, not recomputed
    fresh = shared_context(policy, ro.inputs, r_inputs, g)
    assert torch.allclose(rec.x, fresh.x, atol=1e-5)
    with torch.no_grad():
        a, _ = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g, context=rec)
        b, _ = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g, context=fresh)
        c, _ = score_tokens(policy, ro.inputs, r_inputs, ro.tokens, g)
    v = ro.token_valid
    assert torch.allclose(a.logp[v], c.logp[v], atol=1e-5) and torch.allclose(b.logp[v], c.logp[v], atol=1e-5)
    # and the logp the rollout reported (same policy, same tokens) agree with the re-scored ones
    assert torch.allclose(ro.logp[v], c.logp[v], atol=1e-4)
