"""Speed-related model paths: bf16 autocast, the FourierEmbedding lookup table (opt-in
``ModelConfig.edge_table_size``) and the attention / gather rewrites against direct formulas."""

from __future__ import annotations

import math

import pytest
import torch
from model_fixtures import small_config, synthetic_inputs, tiny_vocab

from grbo.model.attention import GatedAttention, gather_rows
from grbo.model.config import ModelConfig
from grbo.model.embed import FourierEmbedding
from grbo.model.policy import SmartPolicy
from grbo.tokens.vocab import MotionVocab


def test_bf16_autocast_forward_and_backward_run():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(), vocab).eval()  # eval: no history dropping, same graph
    inp = synthetic_inputs(vocab, num_scenes=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = policy(inp)
    logits.float().logsumexp(-1).mean().backward()
    assert logits.dtype == torch.float32 and torch.isfinite(logits).all()  # logits always leave as fp32
    assert policy.pl2a_rel_emb.w1.grad is not None and policy.pl2a_rel_emb.w1.grad.abs().sum() > 0
    ref = policy(inp)
    assert (logits.float() - ref).abs().mean() < 0.05 * ref.abs().mean()


def test_component_mlps_match_the_concatenated_feature_formula():
    torch.manual_seed(0)
    emb = FourierEmbedding(3, 16, 8)
    with torch.no_grad():
        emb.freqs.weight.normal_()
        emb.b1.normal_()
        emb.b2.normal_()
    x = torch.randn(10_000, 3) * 4  # more rows than one chunk
    out = emb(x)
    ang = x.unsqueeze(-1) * emb.freqs.weight * 2 * math.pi  # [E, D, F]
    feat = torch.cat([ang.cos(), ang.sin(), x.unsqueeze(-1)], -1)  # [E, D, 2F+1]
    hid = torch.einsum("edn,dnh->edh", feat, emb.w1) + emb.b1
    hid = torch.nn.functional.layer_norm(hid, (16,)) * emb.ln_weight + emb.ln_bias
    ref = emb.out((torch.einsum("edh,dhk->edk", hid.relu(), emb.w2) + emb.b2).sum(1))
    assert (out - ref).abs().max() < 1e-4


def test_lookup_table_approximates_the_embedding_and_is_exact_on_grid_points():
    torch.manual_seed(0)
    emb = FourierEmbedding(3, 16, 8)
    table = emb.tabulate([0.0, -math.pi, -math.pi], [20.0, math.pi, math.pi], 2001)
    grid = torch.stack([torch.linspace(0, 20, 2001), torch.linspace(-math.pi, math.pi, 2001),
                        torch.linspace(-math.pi, math.pi, 2001)], -1)
    assert (emb(grid, table=table) - emb(grid)).abs().max() < 1e-5
    x = torch.rand(5000, 3) * torch.tensor([20.0, 2 * math.pi, 2 * math.pi]) - torch.tensor([0, math.pi, math.pi])
    err = (emb(x, table=table) - emb(x)).abs().max()
    assert 0 < err < 0.02  # N(0, 1) frequencies: a pessimistic case (trained nano: far smoother)


def test_edge_table_option_changes_logits_only_slightly_and_keeps_cache_equal_to_forward():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    exact = SmartPolicy(small_config(edge_table_size=0), vocab).eval()
    approx = SmartPolicy(small_config(edge_table_size=2048), vocab).eval()
    approx.load_state_dict(exact.state_dict())
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=5)
    with torch.no_grad():
        a, b = exact(inp), approx(inp)
        step, _ = approx.begin(inp)
    assert 0 < (a - b).abs().max() < 1e-3
    assert (step - b[:, :, 1]).abs().max() < 1e-5


def test_engine_edge_tables_are_a_parameter_sharing_view_with_near_exact_rollouts():
    from grbo.sim.rollout import RolloutEngine

    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(edge_table_size=0), vocab).eval()
    view = policy.with_edge_tables(1024)
    assert view.cfg.edge_table_size == 1024 and policy.cfg.edge_table_size == 0
    assert view.head[-1].weight is policy.head[-1].weight  # shared: an update shows through
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=6)
    with torch.no_grad():
        diff = (view(inp) - policy(inp)).abs().max()
        runs = [RolloutEngine(edge_table_size=n).rollout(policy, None, "argmax", 2, inputs=inp,
                                                         gen=torch.Generator().manual_seed(0))
                for n in (0, 1024)]
    assert 0 < diff < 1e-3
    assert torch.equal(runs[0].tokens, runs[1].tokens)  # greedy decoding takes the same tokens
    assert (runs[0].logp - runs[1].logp).abs().max() < 1e-3
    with pytest.raises(ValueError, match="edge_table_size=1"):
        RolloutEngine(edge_table_size=1)


def test_attention_matches_per_edge_keys_and_values():
    torch.manual_seed(0)
    layer = GatedAttention(16, 4, 4, 0.0, bipartite=True)
    x, k, v = torch.randn(2, 5, 16), torch.randn(2, 5, 7, 16), torch.randn(2, 5, 7, 16)
    rel = torch.nn.functional.layer_norm(torch.randn(2, 5, 7, 16), (16,))
    mask = torch.rand(2, 5, 7) > 0.3
    mask[0, 0] = False  # a query without edges
    out = layer(x, k, v, rel, mask)
    # direct formula: keys/values with the projected relative term added per edge
    xd = layer.norm_dst(x)
    q = layer.to_q(xd).unflatten(-1, (4, 4))
    rn = layer.norm_rel(rel)
    kk = (k + layer.to_k_rel(rn)).unflatten(-1, (4, 4))
    vv = (v + layer.to_v_rel(rn)).unflatten(-1, (4, 4))
    score = (kk * q.unsqueeze(-3)).sum(-1).masked_fill(~mask.unsqueeze(-1), -1e30) * layer.scale
    att = score.softmax(-2) * mask.unsqueeze(-1)
    m = torch.einsum("...nh,...nhd->...hd", att, vv).flatten(-2)
    gate = torch.sigmoid(layer.to_g(torch.cat([m, xd], -1)))
    m = m + gate * (layer.to_s(xd) - m)
    y = x + layer.post_norm(layer.to_out(m))
    ref = y + layer.ff_post_norm(layer.ff(layer.ff_pre_norm(y)))
    assert (out - ref).abs().max() < 1e-5


def test_gather_rows_matches_indexing():
    values, idx = torch.randn(3, 9, 4), torch.randint(0, 9, (3, 5, 2))
    ref = torch.stack([values[b][idx[b]] for b in range(3)])
    assert torch.equal(gather_rows(values, idx), ref)


def test_lookup_is_the_linear_interpolation_of_the_grid_values():
    torch.manual_seed(0)
    emb = FourierEmbedding(3, 16, 8)
    table = emb.tabulate([0.0, -1.0, -2.0], [10.0, 1.0, 2.0], 33)
    x = torch.rand(777, 3) * torch.tensor([12.0, 2.4, 4.0]) - torch.tensor([1.0, 1.2, 2.0])  # some outside
    vals = table.vals.view(3, 33, 16)
    ref = torch.zeros(777, 16)
    for d in range(3):
        u = ((x[:, d] - table.lo[d]) * table.scale[d]).clamp(0, 32)
        i0 = u.floor().clamp(max=31).long()
        f = (u - i0).unsqueeze(-1)
        ref += vals[d, i0] * (1 - f) + vals[d, i0 + 1] * f
    assert (table.lookup(x) - ref).abs().max() < 1e-5
    out = table.lookup(x)
    out.square().sum().backward()  # gradients reach the parameters through the grid values
    assert emb.w2.grad is not None and emb.w2.grad.abs().sum() > 0


def test_verified_tables_meet_their_tolerance_and_grow_with_the_frequencies():
    from grbo.model.embed import init_weights

    lo, hi = [0.0, -math.pi, -math.pi], [20.0, math.pi, math.pi]
    x = torch.rand(20_000, 3) * torch.tensor([20.0, 2 * math.pi, 2 * math.pi]) - torch.tensor([0, math.pi, math.pi])
    sizes = []
    for scale in (1.0, 4.0):
        torch.manual_seed(0)
        emb = FourierEmbedding(3, 64, 16)
        emb.apply(init_weights)  # the model's N(0, 0.02) frequencies, then 4x sharper
        with torch.no_grad():
            emb.freqs.weight.mul_(scale)
            table = emb.verified_table(lo, hi, tol=1e-4)
            assert table is not None and emb.table_error(table) <= 1e-4
            sizes.append(table.size)
            # the per-component sums (before the output MLP) stay within the tolerance's scale
            exact = emb._components(x) - emb.b2.sum(0)
            rms = table.vals.square().mean().sqrt()
            assert (table.lookup(x) - exact).abs().max() <= 1e-4 * rms
            assert emb.verified_table(lo, hi, tol=1e-4) is table  # cached: parameters unchanged
            emb.w2.mul_(1.5)  # an in-place update invalidates the cache
            assert emb.verified_table(lo, hi, tol=1e-4) is not table
    assert 1024 <= sizes[0] < sizes[1] <= 1 << 17
    with torch.no_grad():
        emb.freqs.weight.normal_(0, 3.0)  # far too sharp for any table: exact evaluation
        assert emb.verified_table(lo, hi, tol=1e-4, max_size=4096) is None


def test_engine_default_reads_verified_tables_and_stays_next_to_exact():
    from grbo.constants import AUTO_TABLE
    from grbo.sim.rollout import RolloutEngine

    vocab = tiny_vocab()
    torch.manual_seed(0)
    policy = SmartPolicy(small_config(edge_table_size=0), vocab).eval()
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=6)
    assert RolloutEngine().edge_table_size == AUTO_TABLE
    with torch.no_grad():
        auto, exact = policy.with_edge_tables(AUTO_TABLE)(inp), policy(inp)
        runs = [RolloutEngine(edge_table_size=n).rollout(policy, None, "argmax", 2, inputs=inp,
                                                         gen=torch.Generator().manual_seed(0))
                for n in (0, AUTO_TABLE)]
    assert 0 < (auto - exact).abs().max() < 1e-4 * exact.std()
    # the engine's setting wins over the policy's own AUTO default: 0 is exact evaluation
    auto_policy = SmartPolicy(small_config(), vocab).eval()
    auto_policy.load_state_dict(policy.state_dict())
    with torch.no_grad():
        ro = [RolloutEngine(edge_table_size=n, keep_logits=True).rollout(
            pol, None, "argmax", 1, inputs=inp, gen=torch.Generator().manual_seed(0))
            for n, pol in ((0, auto_policy), (0, policy), (AUTO_TABLE, auto_policy))]
    assert torch.equal(ro[0].logits, ro[1].logits) and not torch.equal(ro[0].logits, ro[2].logits)
    trained_1024 = SmartPolicy(small_config(edge_table_size=1024), vocab).eval()
    assert RolloutEngine()._in_precision(trained_1024, None)[0] is trained_1024  # keeps its own tables
    assert torch.equal(runs[0].tokens, runs[1].tokens)
    assert (runs[0].logp - runs[1].logp).abs().max() < 1e-4


def test_temporal_edges_use_a_verified_table_and_edges_outside_it_are_exact():
    torch.manual_seed(0)
    pol = SmartPolicy(ModelConfig.preset("nano"), MotionVocab.default()).eval()
    g = torch.Generator().manual_seed(1)
    e = 20000
    feat = torch.stack([torch.rand(e, generator=g) * 80, (torch.rand(e, generator=g) * 2 - 1) * math.pi,
                        (torch.rand(e, generator=g) * 2 - 1) * math.pi,
                        -torch.randint(1, pol.cfg.span_slots + 1, (e,), generator=g).float()], -1)
    mask = torch.ones(e, dtype=torch.bool)
    table = pol._edge_table("t")
    assert "t" in pol._edge_tables() and "t" not in pol.with_edge_tables(0)._edge_tables()
    with torch.no_grad():
        fast = pol._edge_embedding(pol.t_rel_emb, feat, mask, table).rows
        exact = pol._edge_embedding(pol.t_rel_emb, feat, mask, None).rows
        built = table.resolve(e)
    assert built is not None  # nano at init: a table within the tolerance exists
    outside = feat[:, 0] > 64.0
    assert 0.1 < outside.float().mean() < 0.3
    assert torch.allclose(fast[outside], exact[outside], atol=1e-6)  # beyond the table's range: exact
    err = (fast[~outside] - exact[~outside]).abs().max()
    assert 0 < err < 1e-2, err  # interpolated (normalised rows: unit scale)


def test_inference_chunks_written_in_place_equal_the_module_path_bitwise():
    """Without autograd, FourierEmbedding writes its row chunks into one output (no concatenation):
    the same kernels as ``out`` on each chunk, so the very same values, with and without a table;
    and the autograd path, which concatenates the chunks, gives them too."""
    from grbo.model.embed import _ROW_CHUNK

    torch.manual_seed(0)
    emb = FourierEmbedding(3, 32, 16)
    rows = 2 * _ROW_CHUNK + 123
    x = torch.randn(rows, 3) * torch.tensor([10.0, 3.0, 3.0])
    table = emb.tabulate([0.0, -3.2, -3.2], [40.0, 3.2, 3.2], 256)
    for tab in (None, table):
        with torch.no_grad():
            fast = emb(x, table=tab)
            per_chunk = torch.cat([emb._rows(x[i:i + _ROW_CHUNK], [], tab) for i in range(0, rows, _ROW_CHUNK)])
        assert fast.shape == (rows, 32) and torch.equal(fast, per_chunk)
        if tab is None:  # the autograd path (chunks concatenated) gives the same values
            assert torch.equal(emb(x).detach(), fast)


def test_normalize_rel_is_layer_norm_without_affine_in_values_and_gradients():
    """normalize_rel passes an identity affine (torch's fast CPU kernel): the same values and input
    gradients as a LayerNorm without one."""
    import torch.nn.functional as F

    from grbo.model.attention import normalize_rel

    torch.manual_seed(1)
    x = (torch.randn(500, 64) * 3 + 1).requires_grad_()
    g = torch.randn(500, 64)
    (normalize_rel(x) * g).sum().backward()
    ours = x.grad.clone()
    x.grad = None
    ref = F.layer_norm(x, (64,))
    (ref * g).sum().backward()
    assert torch.equal(normalize_rel(x), ref) and torch.allclose(ours, x.grad, atol=1e-6, rtol=0)
    out = ref.detach()
    assert float(out.mean(-1).abs().max()) < 1e-5 and abs(float(out.std(-1, correction=0).mean()) - 1) < 1e-3
