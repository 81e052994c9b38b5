"""NTP loss: hand-computed cross-entropy, label smoothing, masks and the slot alignment."""

from __future__ import annotations

import math

import torch

from grbo.train.losses import next_token_loss, ntp_targets, token_cross_entropy


def test_cross_entropy_matches_hand_computation():
    # two entries over K = 3; the second is masked out and must not count
    logits = torch.tensor([[0.0, math.log(3.0), 0.0], [5.0, 0.0, 0.0]])
    labels = torch.tensor([1, 2])
    mask = torch.tensor([True, False])
    out = token_cross_entropy(logits, labels, mask)
    # softmax of entry 0 = [1/5, 3/5, 1/5] -> -log(3/5)
    assert math.isclose(out.loss.item(), -math.log(0.6), rel_tol=1e-6)
    assert math.isclose(out.nll.item(), -math.log(0.6), rel_tol=1e-6)
    assert out.accuracy.item() == 1.0 and out.count.item() == 1


def test_label_smoothing_value():
    logits = torch.tensor([[0.0, math.log(3.0), 0.0]])
    out = token_cross_entropy(logits, torch.tensor([1]), torch.tensor([True]), label_smoothing=0.1)
    logp = torch.log(torch.tensor([0.2, 0.6, 0.2]))
    # (1 - eps) * nll + eps * mean over classes of -log p
    want = 0.9 * -logp[1] + 0.1 * -logp.mean()
    assert math.isclose(out.loss.item(), want.item(), rel_tol=1e-6)
    assert math.isclose(out.nll.item(), -math.log(0.6), rel_tol=1e-6)  # nll ignores smoothing


def test_empty_mask_gives_zero_loss_and_zero_grad():
    logits = torch.randn(2, 4, 5, requires_grad=True)
    out = token_cross_entropy(logits, torch.full((2, 4), 7), torch.zeros(2, 4, dtype=torch.bool))
    out.loss.backward()
    assert out.loss.item() == 0.0 and out.count.item() == 0
    assert torch.equal(logits.grad, torch.zeros_like(logits))


def test_bf16_logits_are_scored_in_float32():
    logits = torch.tensor([[0.0, math.log(3.0), 0.0]]).bfloat16()
    out = token_cross_entropy(logits, torch.tensor([1]), torch.tensor([True]))
    assert out.loss.dtype == torch.float32
    assert abs(out.loss.item() + math.log(0.6)) < 1e-2


def test_ntp_targets_shift_by_one_slot_and_use_slots_1_to_16():
    b, a, t = 1, 2, 18
    token = torch.arange(t).repeat(b, a, 1)  # token of slot s is s
    valid = torch.ones(b, a, t, dtype=torch.bool)
    valid[0, 1, 5] = False  # agent 1: slot 5 missing -> outputs at slots 4 (target) and 5 (input) drop
    train_mask = torch.tensor([[True, True]])
    labels, mask = ntp_targets(token, valid, train_mask)
    assert labels.shape == (1, 2, 16)
    assert labels[0, 0].tolist() == list(range(2, 18))  # output slot 1 predicts slot 2 ... 16 -> 17
    # output slot s sits at column s - 1; slots 4 and 5 -> columns 3 and 4
    assert mask[0, 1].tolist() == [c not in (3, 4) for c in range(16)]
    assert bool(mask[0, 0].all())
    _, off = ntp_targets(token, valid, torch.tensor([[True, False]]))
    assert not bool(off[0, 1].any())


def test_next_token_loss_on_perfect_and_uniform_logits():
    k = 6
    token = torch.randint(0, k, (2, 3, 18), generator=torch.Generator().manual_seed(0))
    valid = torch.ones(2, 3, 18, dtype=torch.bool)
    train_mask = torch.ones(2, 3, dtype=torch.bool)
    # logits at slot s put all mass on the token of slot s + 1
    nxt = torch.cat([token[:, :, 1:], token[:, :, -1:]], 2)
    perfect = torch.nn.functional.one_hot(nxt, k).float() * 50.0
    out = next_token_loss(perfect, token, valid, train_mask, label_smoothing=0.0)
    assert out.loss.item() < 1e-6 and out.accuracy.item() == 1.0 and out.count.item() == 2 * 3 * 16
    uniform = next_token_loss(torch.zeros(2, 3, 18, k), token, valid, train_mask, label_smoothing=0.1)
    assert math.isclose(uniform.loss.item(), math.log(k), rel_tol=1e-6)
