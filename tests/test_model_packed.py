"""Packed attention (grbo.model.packed): valid queries only, grouped by neighbour extent, same values."""

import pytest
import torch
from model_fixtures import shared_dir

from grbo.model.attention import GatedAttention
from grbo.model.packed import RelTable, attend, plan_buckets, real_edge_positions


def _neighbourhood(q: int, n: int, m: int, seed: int, prefix: bool = True):
    g = torch.Generator().manual_seed(seed)
    counts = (torch.rand(q, generator=g) ** 3 * (n + 1)).long().clamp(max=n)  # skewed: most rows few edges
    cols = torch.arange(n)
    mask = cols < counts.unsqueeze(1) if prefix else torch.rand(q, n, generator=g) < 0.3
    idx = torch.randint(0, m, (q, n), generator=g)
    valid = torch.rand(q, generator=g) > 0.3
    return idx, mask, valid, g


def test_buckets_hold_every_valid_query_once_with_all_its_edges():
    q, n = 3000, 64
    idx, mask, valid, _ = _neighbourhood(q, n, 500, seed=0)
    buckets = plan_buckets(torch.arange(q), idx, mask, None, valid)
    rows = torch.cat([b.rows for b in buckets])
    assert sorted(rows.tolist()) == torch.nonzero(valid).flatten().tolist()
    assert 2 <= len(buckets) <= 4  # skewed counts: more than one group pays off
    for b in buckets:
        assert torch.equal(b.mask.sum(-1), mask[b.rows].sum(-1))  # no real edge cut off
        assert torch.equal(b.idx, idx[b.rows, :b.idx.shape[1]])
    columns = sum(b.mask.numel() for b in buckets)
    assert columns < 0.5 * q * n, columns  # measured ~0.2 of the padded columns


def test_non_prefix_masks_keep_their_last_real_column():
    q, n = 400, 4
    idx, mask, valid, _ = _neighbourhood(q, n, 50, seed=1, prefix=False)
    for b in plan_buckets(torch.arange(q), idx, mask, None, valid, max_buckets=3):
        assert torch.equal(b.mask.sum(-1), mask[b.rows].sum(-1))


@pytest.mark.parametrize("with_rel", [True, False])
def test_packed_attention_equals_the_padded_layer_on_valid_queries(with_rel):
    torch.manual_seed(0)
    h, heads, d, q, n, m = 32, 4, 8, 1200, 40, 300
    layer = GatedAttention(h, heads, d, 0.1, bipartite=True, has_rel=with_rel).eval()
    idx, mask, valid, g = _neighbourhood(q, n, m, seed=2)
    x = torch.randn(q, h, generator=g)
    k, v = torch.randn(m, heads * d, generator=g), torch.randn(m, heads * d, generator=g)
    rel = None
    if with_rel:
        rows = torch.randn(int(mask.sum()) + 1, h, generator=g)
        rel = RelTable(rows, real_edge_positions(mask))
    with torch.no_grad():
        dense = layer(x, k[idx], v[idx], None if rel is None else rel.dense(), mask)
        packed = attend(layer, x, k, v, plan_buckets(torch.arange(q), idx, mask, rel, valid))
    err = (packed[valid] - dense[valid]).abs().max()
    assert err < 1e-5, err
    assert torch.equal(packed[~valid], x[~valid])  # invalid queries keep their input


@pytest.mark.parametrize("with_rel", [True, False])
def test_indexed_inference_path_equals_the_autograd_path(with_rel):
    torch.manual_seed(0)
    h, heads, d, q, n, m = 32, 4, 8, 900, 40, 300
    layer = GatedAttention(h, heads, d, 0.1, bipartite=True, has_rel=with_rel).eval()
    for p in layer.parameters():  # away from the identity-like init: every projection matters
        torch.nn.init.normal_(p, std=0.2)
    idx, mask, valid, g = _neighbourhood(q, n, m, seed=3, prefix=False)
    mask[:7] = False  # queries without any edge: aggregate zero, the gate passes the skip value
    x = torch.randn(q, h, generator=g)
    k, v = torch.randn(m, heads * d, generator=g), torch.randn(m, heads * d, generator=g)
    rel = RelTable(torch.randn(int(mask.sum()) + 1, h, generator=g), real_edge_positions(mask)) if with_rel else None
    rows = torch.arange(q)
    plain = attend(layer, x, k, v, plan_buckets(rows, idx, mask, rel, valid))  # under autograd: forward
    with torch.no_grad():
        buckets = plan_buckets(rows, idx, mask, rel, valid, heads=heads)
        fast = attend(layer, x, k, v, buckets)
    assert all(b.indexed is not None for b in buckets)
    assert all(b.indexed is None for b in plan_buckets(rows, idx, mask, rel, valid, heads=heads))
    scale = plain[valid].abs().max()
    err = (fast[valid] - plain[valid].detach()).abs().max()
    assert err < 1e-5 * scale, (err, scale)
    assert torch.equal(fast[~valid], x[~valid])


def test_real_edge_positions_index_the_real_edges_in_order():
    mask = torch.tensor([[True, False, True], [False, False, False], [False, True, True]])
    assert real_edge_positions(mask).tolist() == [[0, 0, 1], [1, 1, 1], [1, 2, 3]]


def test_packed_policy_matches_one_padded_group_on_a_real_scene(monkeypatch):
    data = shared_dir() / "data" / "womd"
    if not data.is_dir():
        pytest.skip("../shared/data/womd not present")
    import grbo.model.policy as policy_mod
    from grbo.data.womd import read_scenarios
    from grbo.model.config import ModelConfig
    from grbo.tokens.vocab import MotionVocab

    torch.manual_seed(0)
    pol = policy_mod.SmartPolicy(ModelConfig.preset("nano"), MotionVocab.default()).eval()
    inp = pol.prepare(next(iter(read_scenarios(sorted(data.glob("*.tfrecord"))[2]))))
    with torch.no_grad():
        packed = pol(inp)
        real = policy_mod.plan_buckets

        def padded(rows, idx, mask, rel, valid, **kw):  # every query, one group: the padded computation
            return real(rows, idx, mask, rel, torch.ones_like(valid), max_buckets=1)

        monkeypatch.setattr(policy_mod, "plan_buckets", padded)
        ref = pol(inp)
    ok = inp.valid
    err = (packed[ok].softmax(-1) - ref[ok].softmax(-1)).abs().max()
    assert err < 1e-5, err



def test_teacher_forcing_encodes_only_the_map_its_agents_read():
    """A teacher-forced pass runs the map layers only for the segments its agent slots read (and
    their map-map receptive field): the same logits and gradients as encoding the whole map."""
    data = shared_dir() / "data" / "womd"
    if not data.is_dir():
        pytest.skip("../shared/data/womd not present")
    from grbo.data.womd import read_scenarios
    from grbo.model.attention import flat_key_rows, rows_read
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.tokens.vocab import MotionVocab

    torch.manual_seed(0)
    pol = SmartPolicy(ModelConfig.preset("nano", dropout=0.0), MotionVocab.default()).train()
    inp = pol.prepare(next(iter(read_scenarios(sorted(data.glob("*.tfrecord"))[0]))))
    frame = pol.map_frame(inp)
    idx, mask = pol._map_neighbors(inp.pose, inp.valid, frame.pose, frame.valid, frame.grid, 1)
    need = rows_read(flat_key_rows(idx, frame.valid.shape[1]), mask, frame.valid.numel())
    share = float(need.sum() / frame.valid.sum())
    assert share < 0.6, share  # this scene's agents read 0.39 of its 4,152 segments

    def run(full: bool):
        pol.zero_grad()
        torch.manual_seed(1)  # the same history dropping
        logits = pol(inp, map_enc=pol.encode_map(inp) if full else None)
        (logits[inp.valid].log_softmax(-1)[:, :7].sum()).backward()
        return logits.detach(), {n: p.grad.clone() for n, p in pol.named_parameters() if p.grad is not None}

    pruned, g_pruned = run(False)
    full, g_full = run(True)
    ok = inp.valid
    err = (pruned[ok].softmax(-1) - full[ok].softmax(-1)).abs().max()
    assert err < 1e-5, err
    assert g_pruned.keys() == g_full.keys()
    for name, g in g_full.items():
        rel = (g_pruned[name] - g).norm() / g.norm().clamp(min=1e-12)
        # the map encoder's own gradients to rounding; the rest within 1e-3 (gradients reaching a
        # component MLP through its edge table sum many small terms: ~2e-4 from rounding alone)
        assert rel < (1e-4 if name.startswith("map_") else 1e-3), (name, float(rel))


@pytest.mark.parametrize("recompute", [False, True])
def test_attention_gradients_agree_with_finite_differences(recompute):
    """The autograd path of a layer (gathers, relative embeddings moved to the query and aggregate
    sides, gated update) against numerical differentiation, float64, with and without recomputation."""
    torch.manual_seed(0)
    h, heads, d, e, n, m = 8, 2, 4, 5, 3, 7
    layer = GatedAttention(h, heads, d, 0.0, bipartite=True).double()
    x = torch.randn(e, h, dtype=torch.float64, requires_grad=True)
    k = torch.randn(m, heads * d, dtype=torch.float64, requires_grad=True)
    v = torch.randn(m, heads * d, dtype=torch.float64, requires_grad=True)
    rel = torch.randn(e, n, h, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, m, (e, n))
    mask = torch.rand(e, n) > 0.3
    mask[0] = False  # a query without edges

    def fn(x, k, v, rel):
        return layer.forward_gathered(x, k, v, idx, rel, mask, recompute=recompute)

    assert torch.autograd.gradcheck(fn, (x, k, v, rel), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("recompute", [False, True])
@pytest.mark.parametrize("shared", [True, False])
def test_two_layers_over_shared_buckets_agree_with_finite_differences(recompute, shared, monkeypatch):
    """Two layers reading the same packed groups (``SharedRel``: one gradient product for every use
    of a group's relative embeddings, or autograd's per-use gradients for narrow groups; ``take_rows``:
    gathers whose backward is a gather) against numerical differentiation, float64: d rel sums both
    layers' uses, keys read twice sum too."""
    import grbo.model.packed as packed
    from grbo.model.shared_rel import SharedRel

    monkeypatch.setattr(packed, "SHARED_REL_MIN_COLUMNS", 1 if shared else 1000)
    torch.manual_seed(1)
    h, heads, d, q, n, m = 8, 2, 4, 9, 4, 6
    layers = [GatedAttention(h, heads, d, 0.0, bipartite=True).double() for _ in range(2)]
    idx, mask, valid, _ = _neighbourhood(q, n, m, seed=3)
    idx[:, :2] = 1  # the same key for several columns and queries
    mask[valid.nonzero()[0, 0]] = False  # a valid query without edges
    x = torch.randn(q, h, dtype=torch.float64, requires_grad=True)
    k = torch.randn(m, heads * d, dtype=torch.float64, requires_grad=True)
    v = torch.randn(m, heads * d, dtype=torch.float64, requires_grad=True)
    rows = torch.randn(int(mask.sum()), h, dtype=torch.float64, requires_grad=True)

    def fn(x, k, v, rows):
        plan = plan_buckets(torch.arange(q), idx, mask, RelTable(rows, real_edge_positions(mask)), valid,
                            max_buckets=2, overhead=0)
        assert len(plan) == 2 and all(isinstance(b.rel, SharedRel) == shared for b in plan)
        for layer in layers:
            x = attend(layer, x, k, v, plan, recompute=recompute)
        return x

    assert torch.autograd.gradcheck(fn, (x, k, v, rows), eps=1e-6, atol=1e-6)
