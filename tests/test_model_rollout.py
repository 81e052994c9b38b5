"""Rollout engine and samplers: shapes, frames, reproducibility, re-scoring, CAT-K."""

from __future__ import annotations

import torch
from model_fixtures import small_config, synthetic_inputs, tiny_vocab

from grbo.model.policy import SmartPolicy
from grbo.sampling.base import SAMPLERS, StepContext, get_sampler
from grbo.sampling.catk import closest_among_top_k
from grbo.sampling.top_k import top_k, top_p
from grbo.sim.rollout import RolloutEngine

G = 3


def _setup(seed=0, **kw):
    vocab = tiny_vocab()
    torch.manual_seed(seed)
    pol = SmartPolicy(small_config(**kw), vocab).eval()
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=6, seed=seed)
    return pol, inp


def test_rollout_shapes_frames_and_token_ends():
    pol, inp = _setup()
    ro = RolloutEngine().rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(0), k=5)
    n, a = 2 * G, 6
    assert ro.tokens.shape == ro.logp.shape == ro.entropy.shape == ro.token_valid.shape == (n, a, 16)
    assert ro.pose.shape == (n, a, 16, 3) and ro.traj.shape == (n, a, 80, 3)
    # the trajectory at each token end is the token-end pose (steps 15, 20, ..., 90)
    torch.testing.assert_close(ro.traj[:, :, 4::5], ro.pose, atol=1e-5, rtol=0)
    # scene frame = working frame moved by the origin (100, -50, 0.3)
    torch.testing.assert_close(inp.repeat_interleave(G).to_working(ro.pose), ro.pose_work, atol=1e-4, rtol=0)
    # agent 2 is not valid at step 10: not simulated, it stays where it was
    assert not ro.token_valid[:, 2].any() and ro.token_valid[:, [0, 1, 3, 4, 5]].all()
    assert torch.equal(ro.tokens[:, 2], torch.zeros_like(ro.tokens[:, 2]))
    assert torch.allclose(ro.pose_work[:, 2], inp.pose[:, 2, 1].repeat_interleave(G, 0)[:, None].expand(-1, 16, -1))
    # log-probs are log-probabilities, entropies within [0, log K]
    assert (ro.logp[ro.token_valid] <= 0).all()
    assert (ro.entropy[ro.token_valid] > 0).all() and (ro.entropy <= torch.log(torch.tensor(32.0)) + 1e-4).all()


def test_a_seed_repeats_a_rollout_exactly():
    pol, inp = _setup()
    eng = RolloutEngine()
    a = eng.rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(7), k=10)
    b = eng.rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(7), k=10)
    c = eng.rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(8), k=10)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.traj, b.traj) and torch.equal(a.logp, b.logp)
    assert not torch.equal(a.tokens, c.tokens)
    # the G rollouts of a scene share the history but sample different futures
    assert not torch.equal(a.tokens[0], a.tokens[1])


def test_a_rollout_without_scores_samples_the_same_trajectories():
    pol, inp = _setup()
    a = RolloutEngine().rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(3), k=10)
    b = RolloutEngine(scores=False).rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(3),
                                            k=10)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.traj, b.traj)
    assert b.logp is None and b.entropy is None and a.logp.abs().sum() > 1.0


def test_teacher_forced_rescoring_reproduces_rollout_logp():
    pol, inp = _setup()
    ro = RolloutEngine().rollout(pol, None, "top_k", G, inputs=inp, gen=torch.Generator().manual_seed(3), k=8)
    tf = inp.repeat_interleave(G).with_future(ro.tokens, ro.pose_work, ro.token_valid)
    with torch.no_grad():
        logp = torch.log_softmax(pol(tf, group_size=G), -1)[:, :, 1:17].gather(-1, ro.tokens.unsqueeze(-1)).squeeze(-1)
    v = ro.token_valid
    torch.testing.assert_close(logp[v], ro.logp[v], atol=1e-4, rtol=1e-4)


def test_argmax_rollout_is_deterministic_and_greedy():
    pol, inp = _setup()
    eng = RolloutEngine(keep_logits=True)
    a = eng.rollout(pol, None, "argmax", 2, inputs=inp)
    assert torch.equal(a.tokens[0::2], a.tokens[1::2])  # both rollouts of each scene agree
    greedy = a.logits.argmax(-1)
    assert torch.equal(a.tokens[a.token_valid], greedy[a.token_valid])


def test_rollout_with_grad_builds_a_graph():
    pol, inp = _setup()
    ro = RolloutEngine(with_grad=True, keep_logits=True).rollout(pol, None, "top_k", 2, inputs=inp, k=4)
    ro.logits.logsumexp(-1).mean().backward()
    assert pol.fusion[0].weight.grad.abs().sum() > 0


def _ctx(n, k_vocab, target=None):
    pose = torch.zeros(n, 3)
    ends = torch.stack([torch.arange(k_vocab).float(), torch.zeros(k_vocab), torch.zeros(k_vocab)], -1)

    def end_fn(ids):  # token i ends i metres ahead
        return ends[ids]
    return StepContext(step=0, pose=pose, ttype=torch.zeros(n, dtype=torch.long), box=torch.tensor([[4.8, 2.0]] * n),
                       active=torch.ones(n, dtype=torch.bool), target=target,
                       target_valid=None if target is None else torch.tensor([True, False]), end_pose_fn=end_fn)


def test_samplers_respect_their_candidate_sets():
    logits = torch.tensor([[0.0, 5.0, 4.0, 3.0, -1.0, 2.0]]).repeat(500, 1)
    gen = torch.Generator().manual_seed(0)
    ctx = _ctx(500, 6)
    assert set(top_k(logits, ctx, gen, k=2).tolist()) == {1, 2}
    assert torch.equal(top_k(logits, ctx, gen, k=1), torch.ones(500, dtype=torch.long))
    # p(1) = 0.63 < 0.7 -> nucleus {1, 2}; p = 0.5 -> {1}
    assert set(top_p(logits, ctx, gen, p=0.7).tolist()) == {1, 2}
    assert set(top_p(logits, ctx, gen, p=0.5).tolist()) == {1}
    assert {"argmax", "temperature", "top_k", "top_p", "catk"} <= set(SAMPLERS)
    assert get_sampler("catk") is closest_among_top_k


def test_catk_takes_the_top_k_token_closest_to_the_target():
    logits = torch.tensor([[0.0, 5.0, 4.0, 3.0, -1.0, 2.0]] * 2)
    target = torch.tensor([[4.2, 0.0, 0.0], [4.2, 0.0, 0.0]])  # token 4 is nearest but not in the top 3
    ids = closest_among_top_k(logits, _ctx(2, 6, target), torch.Generator().manual_seed(0), k=3)
    # row 0 has a target: of tokens {1, 2, 3}, token 3 ends nearest 4.2 m; row 1 has none: greedy
    assert ids.tolist() == [3, 1]


def test_catk_rollout_follows_the_log_better_than_top_k():
    pol, inp = _setup()
    eng = RolloutEngine()
    gen = torch.Generator().manual_seed(0)
    catk = eng.rollout(pol, None, "catk", 2, inputs=inp, gen=gen, target="log", k=32)
    free = eng.rollout(pol, None, "top_k", 2, inputs=inp, gen=gen, k=32)
    gt = inp.gt_pose[:, :, 2:].repeat_interleave(2, 0)
    v = catk.token_valid & inp.gt_valid[:, :, 2:].repeat_interleave(2, 0)
    err_catk = (catk.pose_work[..., :2] - gt[..., :2]).norm(dim=-1)[v].mean()
    err_free = (free.pose_work[..., :2] - gt[..., :2]).norm(dim=-1)[v].mean()
    assert err_catk < 0.5 * err_free


def test_agents_that_cannot_matter_do_not_change_the_rollout():
    pol, _ = _setup()
    padded = synthetic_inputs(pol.vocab, num_scenes=2, num_agents=9, num_padded=3, seed=4)
    real = padded.take_agents(torch.arange(6).expand(2, -1))
    eng = RolloutEngine()
    a = eng.rollout(pol, None, "argmax", 2, inputs=real)
    b = eng.rollout(pol, None, "argmax", 2, inputs=padded)
    assert torch.equal(a.tokens, b.tokens[:, :6])
    torch.testing.assert_close(a.traj, b.traj[:, :6], atol=1e-5, rtol=0)
    assert not b.token_valid[:, 6:].any() and a.token_valid[:, [0, 1, 3, 4, 5]].all()


def test_chunked_top_k_equals_torch_topk():
    """top_k_rows (chunk maxima, then a top-k over the k best chunks) returns topk's values exactly,
    and columns holding them, for wide rows with -inf entries, repeated values and k up to 64."""
    from grbo.sampling.base import top_k_rows

    gen = torch.Generator().manual_seed(3)
    x = torch.randn(300, 2048, generator=gen) * 4
    x[:20] = x[:20].round()  # many ties
    x[20:40, :1900] = float("-inf")
    x[40, :] = 0.0
    for k in (1, 5, 32, 48, 64):
        val, idx = top_k_rows(x, k)
        ref = x.topk(k, dim=-1).values
        assert val.shape == (300, k) and torch.equal(val, ref)
        assert torch.equal(x.gather(1, idx), val)
        assert int(torch.sort(idx, -1).values.diff(dim=-1).eq(0).sum()) == 0  # distinct columns per row
        uval, uidx = top_k_rows(x, k, sorted=False)  # the same set, in no particular order
        assert torch.equal(uval.sort(-1, descending=True).values, ref) and torch.equal(x.gather(1, uidx), uval)
    narrow = torch.randn(7, 100, generator=gen)
    assert torch.equal(top_k_rows(narrow, 48)[1], narrow.topk(48, dim=-1).indices)  # plain topk below 4 chunks
