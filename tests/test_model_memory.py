"""Recomputed edge embeddings (ModelConfig.recompute_edges): same loss, same gradients, less memory."""

from __future__ import annotations

import pytest
import torch
from model_fixtures import shared_dir, small_config, synthetic_inputs, tiny_vocab

from grbo.model.config import ModelConfig
from grbo.model.embed import _ROW_CHUNK, FourierEmbedding
from grbo.model.policy import SmartPolicy
from grbo.model.recompute import embed_edges


def _pair(cfg: ModelConfig, vocab) -> tuple[SmartPolicy, SmartPolicy]:
    """Two policies with identical weights: recompute_edges on and off (training mode)."""
    import dataclasses

    torch.manual_seed(0)
    on = SmartPolicy(dataclasses.replace(cfg, recompute_edges=True), vocab).train()
    off = SmartPolicy(dataclasses.replace(cfg, recompute_edges=False), vocab).train()
    off.load_state_dict(on.state_dict())
    return on, off


def _loss_and_grads(pol: SmartPolicy, inp) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A next-token-style loss (log-sum-exp minus the logit of the next logged token)."""
    pol.zero_grad(set_to_none=True)
    torch.manual_seed(5)  # same history dropping in both runs
    logits = pol(inp)[:, :, :-1]
    target = inp.token[:, :, 1:].clamp(max=logits.shape[-1] - 1)
    nll = logits.logsumexp(-1) - logits.gather(-1, target.unsqueeze(-1)).squeeze(-1)
    loss = nll[inp.valid[:, :, 1:]].mean()
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in pol.named_parameters() if p.grad is not None}


def _assert_same(on: SmartPolicy, off: SmartPolicy, inp) -> None:
    loss_on, g_on = _loss_and_grads(on, inp)
    loss_off, g_off = _loss_and_grads(off, inp)
    assert torch.equal(loss_on, loss_off)  # forward values are bit-identical
    assert g_on.keys() == g_off.keys() and len(g_on) > 100
    for name, g in g_off.items():
        err = (g_on[name] - g).norm() / g.norm().clamp_min(1e-30)
        assert err <= 1e-5, f"{name}: relative gradient error {float(err):.2e}"
    # the edge embeddings did get gradients
    for emb in ("map_rel_emb", "pl2a_rel_emb", "a2a_rel_emb", "t_rel_emb"):
        assert g_on[f"{emb}.w1"].abs().sum() > 0


def test_embed_edges_recompute_matches_plain_over_several_chunks():
    torch.manual_seed(0)
    emb = FourierEmbedding(3, 16, 8)
    feat = torch.randn(2 * _ROW_CHUNK + 123, 3) * torch.tensor([10.0, 3.0, 3.0])
    outs, grads = [], []
    for rc in (False, True):
        emb.zero_grad(set_to_none=True)
        out = embed_edges(emb, feat, recompute=rc, chunk_rows=_ROW_CHUNK)  # 3 checkpointed chunks
        (out * torch.linspace(-1, 1, 16)).square().sum().backward()
        outs.append(out.detach())
        grads.append([p.grad.clone() for p in emb.parameters()])
    assert outs[0].shape == (feat.shape[0], 16)
    assert torch.equal(outs[0], outs[1])
    for g_off, g_on in zip(*grads):
        assert (g_on - g_off).norm() <= 1e-5 * g_off.norm()
    with pytest.raises(ValueError, match="multiple"):
        embed_edges(emb, feat, recompute=True, chunk_rows=_ROW_CHUNK + 1)


def test_recompute_gives_the_same_loss_and_gradients_on_synthetic_scenes():
    vocab = tiny_vocab()
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=8, num_segments=300, seed=3)
    on, off = _pair(small_config(edge_table_size=0), vocab)  # the exact per-edge MLPs
    _assert_same(on, off, inp)


def _saved_bytes(pol: SmartPolicy, inp) -> int:
    """Bytes of the distinct tensors autograd keeps for backward of one forward."""
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        pol(inp).sum()
    return sum(seen.values())


def test_recompute_cuts_the_memory_kept_for_backward():
    vocab = tiny_vocab()
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=8, num_segments=1500, seed=4, extent=60.0)
    on, off = _pair(small_config(edge_table_size=0), vocab)  # the exact per-edge MLPs
    kept_on, kept_off = _saved_bytes(on, inp), _saved_bytes(off, inp)
    # measured: about 0.2 of the plain path on this map-heavy scene
    assert kept_on < 0.4 * kept_off, (kept_on, kept_off)
    with torch.no_grad():  # inference is unaffected
        assert torch.equal(on.eval()(inp), off.eval()(inp))
    # the default verified edge tables keep no more: the tables, not their grid MLPs' intermediates
    # (which were 0.6x the whole plain path here before tabulation was checkpointed)
    torch.manual_seed(0)
    tables = SmartPolicy(small_config(), vocab).train()
    assert tables.cfg.edge_table_size == -1
    kept_tables = _saved_bytes(tables, inp)
    assert kept_tables < 1.05 * kept_on, (kept_tables, kept_on)
    # ... and the map edges of this scene did go through a table (enough edges under autograd)
    assert tables.map_rel_emb.__dict__.get("_verified_size", 0) >= 1024


def test_recompute_matches_on_a_real_scene():
    data = shared_dir() / "data" / "womd"
    if not data.is_dir():
        pytest.skip("../shared/data/womd not present")
    from grbo.data.womd import read_scenarios
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.default()
    scn = next(iter(read_scenarios(sorted(data.glob("*.tfrecord")))))
    on, off = _pair(ModelConfig.preset("nano", dropout=0.0), vocab)
    inp = on.prepare(scn)
    assert inp.map_valid.sum() > 1000
    _assert_same(on, off, inp)


def test_forward_gathered_recompute_matches_the_plain_layer_with_dropout():
    from grbo.model.attention import GatedAttention

    torch.manual_seed(0)
    layer = GatedAttention(16, 2, 4, 0.3, bipartite=False).train()
    x = torch.randn(50, 16, requires_grad=True)
    k, v = torch.randn(60, 8, requires_grad=True), torch.randn(60, 8)
    idx = torch.randint(0, 60, (50, 7))
    rel, mask = torch.randn(50, 7, 16), torch.rand(50, 7) > 0.3
    runs = []
    for rc in (False, True):
        layer.zero_grad(set_to_none=True)
        x.grad = k.grad = None
        torch.manual_seed(9)  # same dropout masks
        out = layer.forward_gathered(x, k, v, idx, rel, mask, recompute=rc)
        out.square().sum().backward()
        runs.append((out.detach(), x.grad.clone(), k.grad.clone(), layer.to_q.weight.grad.clone()))
    assert torch.equal(runs[0][0], runs[1][0])
    for g_off, g_on in zip(runs[0][1:], runs[1][1:]):
        assert (g_on - g_off).norm() <= 1e-5 * g_off.norm()
    # the gathered form is forward over pre-gathered keys and values
    with torch.no_grad():
        layer.eval()
        plain = layer(x, k[idx], v[idx], rel, mask)
        assert torch.allclose(layer.forward_gathered(x, k, v, idx, rel, mask), plain, atol=1e-6)


def test_recompute_attention_same_loss_and_gradients_and_less_memory():
    import dataclasses

    vocab = tiny_vocab()
    inp = synthetic_inputs(vocab, num_scenes=1, num_agents=8, num_segments=1500, seed=4, extent=60.0)
    cfg = dataclasses.replace(small_config(), dropout=0.1)
    torch.manual_seed(0)
    on = SmartPolicy(dataclasses.replace(cfg, recompute_attention=True), vocab).train()
    off = SmartPolicy(cfg, vocab).train()
    off.load_state_dict(on.state_dict())
    _assert_same(on, off, inp)  # dropout and history dropping on: the same masks in the recomputation
    kept_on, kept_off = _saved_bytes(on, inp), _saved_bytes(off, inp)
    # measured: 0.49 of the default path on this map-heavy scene
    assert kept_on < 0.75 * kept_off, (kept_on, kept_off)
