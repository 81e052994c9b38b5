"""SmartPolicy: sizes, causality, cached == teacher-forced, agent-order and padding invariance."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from model_fixtures import permute_agents, shared_dir, small_config, synthetic_inputs, tiny_vocab

from grbo.errors import ConfigError
from grbo.model.config import ModelConfig
from grbo.model.policy import SmartPolicy, count_parameters

# Reference section 3.4 (computed from the CAT-K module definitions).
REFERENCE_PARAMS = {"nano": 1_161_344, "mini": 3_433_984, "tiny": 7_001_024}


@pytest.mark.parametrize("name", sorted(REFERENCE_PARAMS))
def test_preset_parameter_counts_match_the_reference(name):
    vocab = tiny_vocab(2048)
    n = count_parameters(SmartPolicy(ModelConfig.preset(name), vocab))
    # our agent-kind table has 4 rows (OTHER included) where CAT-K has 3: +h parameters
    assert abs(n - REFERENCE_PARAMS[name]) / REFERENCE_PARAMS[name] < 0.05
    assert abs(n - REFERENCE_PARAMS[name]) <= 128


def test_goal_input_adds_an_embedding_and_changes_logits():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    plain = SmartPolicy(small_config(), vocab).eval()
    torch.manual_seed(0)
    goal = SmartPolicy(small_config(use_goal=True), vocab).eval()
    assert count_parameters(goal) > count_parameters(plain)
    inp = synthetic_inputs(vocab, num_agents=5)
    moved = dataclasses.replace(inp, goal=inp.goal + 10.0)
    with torch.no_grad():
        assert torch.equal(plain(inp), plain(moved))  # goal unused when off
        assert not torch.allclose(goal(inp), goal(moved))


def _policy(vocab, **kw):
    torch.manual_seed(1)
    return SmartPolicy(small_config(**kw), vocab).eval()


def test_changing_a_later_token_never_changes_earlier_logits():
    vocab = tiny_vocab()
    pol = _policy(vocab)
    inp = synthetic_inputs(vocab, num_agents=7, seed=3)
    later = inp.token.clone()
    later[:, :, 10:] = (later[:, :, 10:] + 5) % vocab.size
    pose = inp.pose.clone()
    pose[:, :, 10:, :2] += 3.0
    changed = dataclasses.replace(inp, token=later, pose=pose)
    with torch.no_grad():
        a, b = pol(inp), pol(changed)
    assert torch.equal(a[:, :, :10], b[:, :, :10])
    assert not torch.allclose(a[:, :, 10:], b[:, :, 10:])


def _incremental_logits(pol, inp):
    logits, cache = pol.begin(inp, 1)
    out = [logits]
    for s in range(2, inp.num_slots):
        out.append(pol.step(cache, inp.token[:, :, s], inp.pose[:, :, s], inp.valid[:, :, s]))
    return torch.stack(out, 2)  # slots 1 .. 17


def test_cached_incremental_decoding_equals_teacher_forced_forward():
    vocab = tiny_vocab()
    pol = _policy(vocab, pl2a_max_neighbors=8, a2a_max_neighbors=3)  # caps bind in this scene
    inp = synthetic_inputs(vocab, num_scenes=2, num_agents=9, num_segments=60, seed=5, extent=20.0)
    with torch.no_grad():
        full = pol(inp)[:, :, 1:]
        inc = _incremental_logits(pol, inp)
    valid = inp.valid[:, :, 1:]
    assert valid.sum() > 200
    torch.testing.assert_close(inc[valid], full[valid], atol=1e-5, rtol=1e-5)


def test_cached_equals_uncached_on_a_real_scene():
    data = shared_dir() / "data" / "womd"
    if not data.is_dir():
        pytest.skip("../shared/data/womd not present")
    from grbo.data.womd import read_scenarios
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.default()
    torch.manual_seed(0)
    pol = SmartPolicy(ModelConfig.preset("nano", dropout=0.0), vocab).eval()
    scn = next(iter(read_scenarios(sorted(data.glob("gpudrive_bada*.tfrecord")))))
    inp = pol.prepare(scn)
    assert inp.sim_mask.sum() == 9 and inp.map_valid.sum() > 1000
    with torch.no_grad():
        full = pol(inp)[:, :, 1:]
        inc = _incremental_logits(pol, inp)
    valid = inp.valid[:, :, 1:]
    torch.testing.assert_close(inc[valid], full[valid], atol=1e-5, rtol=1e-5)


def test_reordering_agents_permutes_logits_only():
    vocab = tiny_vocab()
    pol = _policy(vocab)
    inp = synthetic_inputs(vocab, num_agents=8, seed=7)
    perm = torch.tensor([5, 2, 7, 0, 3, 1, 6, 4])
    with torch.no_grad():
        a = pol(inp)[:, perm]
        b = pol(permute_agents(inp, perm))
    valid = inp.valid[:, perm]
    torch.testing.assert_close(a[valid], b[valid], atol=1e-5, rtol=1e-5)


def test_padding_agents_does_not_change_real_agents():
    vocab = tiny_vocab()
    pol = _policy(vocab)
    padded = synthetic_inputs(vocab, num_agents=9, num_padded=3, seed=11)
    real = _take_agents(padded, torch.arange(6))
    with torch.no_grad():
        a = pol(real)
        b = pol(padded)[:, :6]
    valid = real.valid
    torch.testing.assert_close(a[valid], b[valid], atol=1e-5, rtol=1e-5)


def _take_agents(inp, idx):
    return permute_agents(inp, idx)


def test_vocab_size_mismatch_is_a_config_error():
    with pytest.raises(ConfigError, match="vocab_size=2048 but the vocabulary has 32"):
        SmartPolicy(ModelConfig.preset("nano"), tiny_vocab(32))
    with pytest.raises(ConfigError, match="preset 'huge' unknown"):
        ModelConfig.preset("huge")
    with pytest.raises(ConfigError, match="dropout"):
        ModelConfig(dropout=1.5)


def test_training_mode_drops_history_and_backpropagates():
    vocab = tiny_vocab()
    torch.manual_seed(0)
    pol = SmartPolicy(small_config(hist_drop_prob=0.5), vocab).train()
    inp = synthetic_inputs(vocab, num_agents=4)
    logits = pol(inp)
    loss = torch.nn.functional.cross_entropy(logits[:, :, 1:-1].reshape(-1, vocab.size),
                                             inp.token[:, :, 2:].reshape(-1))
    loss.backward()
    grads = [p.grad for p in pol.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads if g is not None)
    assert pol.head[-1].weight.grad.abs().sum() > 0
    assert pol.t_rel_emb.w1.grad.abs().sum() > 0  # temporal relative embedding gets gradient
