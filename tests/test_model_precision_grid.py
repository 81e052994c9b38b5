"""The grid neighbour search equals the full search, and the bf16 inference copy of the policy
(``SmartPolicy.cast``, ``RolloutEngine(precision="bf16")``) stays close to fp32."""

from __future__ import annotations

import torch
from model_fixtures import small_config, synthetic_inputs, tiny_vocab

import grbo.model.grid as grid_mod
from grbo.model.attention import radius_neighbors
from grbo.model.grid import build_grid, grid_radius_neighbors
from grbo.model.policy import SmartPolicy
from grbo.sim.rollout import RolloutEngine


def _sorted_dists(q, k, idx, mask):
    """Per query, the distances of its neighbours sorted (padding -1): [B, Q, n]."""
    kk = torch.stack([k[b][idx[b]] for b in range(k.shape[0])])  # [B, Q, n, 2]
    d = (q.unsqueeze(2) - kk).square().sum(-1).sqrt()
    return torch.where(mask, d, torch.full_like(d, -1.0)).sort(-1).values


def test_grid_search_finds_the_same_neighbours_as_the_full_search():
    g = torch.Generator().manual_seed(0)
    b, n, q = 2, 3000, 700
    keys = (torch.rand(b, n, 2, generator=g) - 0.5) * 300
    keys[1] = keys[1] * 0.5 + 40  # a second scene with another extent and origin
    k_valid = torch.rand(b, n, generator=g) > 0.2
    queries = (torch.rand(b, q, 2, generator=g) - 0.5) * 360  # some outside the keys' extent
    q_valid = torch.rand(b, q, generator=g) > 0.1
    for radius, cap, lists in ((20.0, 64, True), (10.0, 100, True), (20.0, 5, True), (20.0, 64, False)):
        grid = build_grid(keys, k_valid, radius, lists=lists)
        assert grid is not None and grid.lists == lists
        i1, m1 = radius_neighbors(queries, keys, radius, cap, query_valid=q_valid, key_valid=k_valid)
        i2, m2 = grid_radius_neighbors(queries, keys, grid, radius, cap, query_valid=q_valid, key_valid=k_valid)
        assert i1.shape == i2.shape and torch.equal(m1.sum(-1), m2.sum(-1))
        assert int(m1.sum()) > 1000
        assert torch.allclose(_sorted_dists(queries, keys, i1, m1), _sorted_dists(queries, keys, i2, m2))
        assert torch.equal(i1, i2) and torch.equal(m1, m2)  # ties broken alike: the very same lists
        d2 = _sorted_dists(queries, keys, i2, m2)
        assert float(d2.max()) <= radius
    # a list holds about 1.4x the keys of a radius disc (+ padding), 3 x 3 buckets about 2.9x
    lists, buckets = build_grid(keys, k_valid, 20.0), build_grid(keys, k_valid, 20.0, lists=False)
    assert lists.table.shape[-1] < 9 * buckets.table.shape[-1] / 1.5
    # keys as queries, without themselves
    grid = build_grid(keys, k_valid, 10.0)
    i1, m1 = radius_neighbors(keys, keys, 10.0, 100, query_valid=k_valid, key_valid=k_valid, exclude_self=True)
    i2, m2 = grid_radius_neighbors(keys, keys, grid, 10.0, 100, query_valid=k_valid, key_valid=k_valid,
                                   exclude_self=True)
    own = torch.arange(n).view(1, n, 1)
    assert not bool(((i2 == own) & m2).any())
    assert torch.allclose(_sorted_dists(keys, keys, i1, m1), _sorted_dists(keys, keys, i2, m2))


def test_equal_distances_are_broken_by_key_index_in_both_searches():
    keys = torch.zeros(1, 700, 2)
    keys[0, :, 0] = torch.arange(700) % 7  # 100 keys at each of 7 points
    q = torch.tensor([[[0.2, 0.0]]])
    ones = torch.ones(1, 700, dtype=torch.bool)
    full = radius_neighbors(q, keys, 20.0, 10, query_valid=ones[:, :1], key_valid=ones)
    grid = grid_radius_neighbors(q, keys, build_grid(keys, ones, 20.0), 20.0, 10, query_valid=ones[:, :1],
                                 key_valid=ones)
    assert full[0][0, 0].tolist() == grid[0][0, 0].tolist() == list(range(0, 70, 7))  # x = 0: lowest ids


def test_oversized_candidate_lists_fall_back_to_coarser_cells_then_buckets(monkeypatch):
    g = torch.Generator().manual_seed(1)
    keys = (torch.rand(1, 2000, 2, generator=g) - 0.5) * 200
    queries = (torch.rand(1, 300, 2, generator=g) - 0.5) * 240
    ok_k, ok_q = torch.ones(1, 2000, dtype=torch.bool), torch.ones(1, 300, dtype=torch.bool)
    full = radius_neighbors(queries, keys, 20.0, 64, query_valid=ok_q, key_valid=ok_k)
    fine = build_grid(keys, ok_k, 20.0)
    entries = fine.table.numel()
    for limit, lists in ((entries - 1, True), (1000, False)):  # coarser lists, then 3 x 3 buckets
        monkeypatch.setattr(grid_mod, "MAX_TABLE_ENTRIES", limit)
        grid = build_grid(keys, ok_k, 20.0)
        assert grid.lists == lists and (not lists or grid.cell > fine.cell)
        got = grid_radius_neighbors(queries, keys, grid, 20.0, 64, query_valid=ok_q, key_valid=ok_k)
        assert torch.equal(got[0], full[0]) and torch.equal(got[1], full[1])


def test_grid_handles_degenerate_key_sets():
    keys = torch.zeros(1, 600, 2)
    assert build_grid(keys, torch.zeros(1, 600, dtype=torch.bool), 20.0) is None  # no valid key
    far = keys.clone()
    far[0, 1] = 1e7  # a spread of 10,000 km would need too many cells: full search instead
    assert build_grid(far, torch.ones(1, 600, dtype=torch.bool), 20.0) is None


def test_policy_logits_are_the_same_with_and_without_the_grid(monkeypatch):
    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(), vocab).eval()
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=12, num_segments=1500, extent=80.0)
    with torch.no_grad():
        monkeypatch.setattr(grid_mod, "GRID_MIN_KEYS", 512)
        assert policy.encode_map(inp).grid is not None
        with_grid = policy(inp)
        monkeypatch.setattr(grid_mod, "GRID_MIN_KEYS", 10**9)
        assert policy.encode_map(inp).grid is None
        full = policy(inp)
    assert (with_grid - full).abs().max() < 1e-4


def test_bf16_copy_is_close_to_fp32_and_leaves_the_policy_alone():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(), vocab).eval()
    with torch.no_grad():
        policy.pl2a_rel_emb.freqs.weight.normal_()  # trained-like frequencies: angles of many radians
    inp = synthetic_inputs(vocab, num_scenes=2, num_segments=200)
    low = policy.cast(torch.bfloat16)
    assert policy.dtype == torch.float32 and low.dtype == torch.bfloat16
    assert low.pl2a_rel_emb.freqs.weight.dtype == torch.float32
    assert torch.equal(low.pl2a_rel_emb.freqs.weight, policy.pl2a_rel_emb.freqs.weight)
    with torch.no_grad():
        ref, out = policy(inp), low(inp)
    assert out.dtype == torch.float32
    m = inp.valid
    assert float((out - ref)[m].abs().mean()) < 0.03 * float(ref[m].abs().mean()) + 1e-3
    p_ref, p_out = torch.log_softmax(ref, -1), torch.log_softmax(out, -1)
    kl = (p_ref.exp() * (p_ref - p_out)).sum(-1)[m].mean()
    assert float(kl) < 1e-3


def test_bf16_rollouts_follow_fp32_rollouts_closely():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(), vocab).eval()
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=8)
    fp = RolloutEngine().rollout(policy, None, "top_k", 4, inputs=inp, gen=torch.Generator().manual_seed(0), k=1)
    engine = RolloutEngine(precision="bf16")
    bf = engine.rollout(policy, None, "top_k", 4, inputs=inp, gen=torch.Generator().manual_seed(0), k=1)
    assert bf.traj.dtype == torch.float32 and bf.logp.dtype == torch.float32
    v = fp.token_valid
    agree = float((fp.tokens == bf.tokens)[v].float().mean())
    assert agree > 0.8  # greedy decoding: bf16 picks the fp32 argmax almost always
    first = engine._cast
    engine.rollout(policy, None, "top_k", 1, inputs=inp, k=1)
    assert engine._cast is first  # unchanged policy: the cast copy is reused
    with torch.no_grad():
        policy.head[-1].bias.add_(1.0)
    engine.rollout(policy, None, "top_k", 1, inputs=inp, k=1)
    assert engine._cast is not first  # an in-place update makes a fresh copy
