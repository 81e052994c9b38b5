"""Rolling matching, detokenization, track preparation (reference 2.2, 2.3, 2.5)."""

from __future__ import annotations

import math

import pytest
import torch
from _tokens_helpers import make_scenario, random_tracks

from grbo.data.scenario import collate
from grbo.tokens.build import BuildConfig, build_vocab
from grbo.tokens.match import best_token, detokenize, end_poses, extrapolate_history, fill_gaps, tokenize


def straight_tracks(speeds: torch.Tensor, heading: float = 0.4) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-speed straight tracks: xy [N, 91, 2], heading [N, 91]."""
    t = torch.arange(91) * 0.1
    d = speeds[:, None] * t  # [N, 91]
    xy = torch.stack([10.0 + d * math.cos(heading), -5.0 + d * math.sin(heading)], -1)
    return xy, torch.full(d.shape, heading)


@pytest.fixture(scope="module")
def vocab():
    xy, heading = random_tracks(200, seed=3)
    xs, hs = straight_tracks(torch.arange(0.0, 20.0, 0.02))  # the data holds straight motion 0 .. 20 m/s
    scn = make_scenario(torch.cat([xy, xs]), torch.cat([heading, hs]))
    return build_vocab([scn], BuildConfig(size=1024, reserve=0.0, fill_pool=50_000))  # data tokens first


@pytest.fixture(scope="module")
def scene():
    xy, heading = random_tracks(12, seed=7)
    valid = torch.ones(12, 91, dtype=torch.bool)
    valid[1, :23] = False  # appears mid-track (off the 5-step grid)
    valid[2, 60:] = False  # disappears
    valid[3, :10] = False  # first seen at the current step
    kind = torch.tensor([0, 0, 0, 0, 1, 2, 3, 0, 0, 0, 0, 0])
    return make_scenario(xy, heading, valid, kind)


def _start_poses(tok):
    return torch.cat([tok.start_pose.unsqueeze(2), tok.pose[:, :, :-1]], 2)


def test_detokenize_reproduces_the_tokenized_poses_exactly(scene, vocab):
    tok = tokenize(scene, vocab)
    ttype = tok.ttype.unsqueeze(-1).expand_as(tok.token)
    end = detokenize(_start_poses(tok), tok.token, ttype, vocab)[..., -1, :]
    assert tok.valid.sum() > 150
    assert torch.equal(end[tok.valid], tok.pose[tok.valid])
    # where a slot is not valid, the pose is the prepared log pose (the reset)
    assert torch.equal(tok.pose[~tok.valid & tok.gt_valid], tok.gt_pose[~tok.valid & tok.gt_valid])


def test_best_token_equals_the_rolling_matching_token(scene, vocab):
    tok = tokenize(scene, vocab)
    ttype = tok.ttype.unsqueeze(-1).expand_as(tok.token)
    labels = best_token(_start_poses(tok), tok.gt_pose, ttype, vocab)
    assert torch.equal(labels[tok.valid], tok.token[tok.valid])


def test_end_poses_agree_with_detokenize(vocab):
    pose = torch.tensor([[3.0, -2.0, 0.7], [100.0, 50.0, -2.9]])
    ttype = torch.tensor([0, 1])
    ends = end_poses(pose, ttype, vocab)  # [2, K, 3]
    ids = torch.arange(vocab.size)
    k = vocab.size
    det = detokenize(pose[:, None].expand(-1, k, -1), ids.expand(2, -1), ttype[:, None].expand(-1, k), vocab)
    det = det[..., -1, :]
    assert ends.shape == (2, vocab.size, 3)
    assert torch.allclose(ends, det)


def test_straight_constant_speed_track_is_reproduced_within_resolution(vocab):
    xy, heading = straight_tracks(torch.tensor([8.2]), 1.1)  # a speed and direction not in the data
    scn = make_scenario(xy, heading)
    tok = tokenize(scn, vocab)
    err = (tok.pose[..., :2] - tok.gt_pose[..., :2]).norm(dim=-1)
    assert tok.valid.all()
    # k-disk tol = 0.05 m: each step starts up to one tol off the log and ends within about one more
    assert err.mean() < 0.035 and err.max() < 2 * 0.05
    assert (tok.pose[..., 2] - 1.1).abs().max() < 0.05  # 0.05 rad turns a 4.8 m box corner by 0.12 m
    traj, valid = tok.trajectory(vocab)
    hz = (traj[..., :2] - xy[:, None, 1:]).norm(dim=-1)
    assert valid.all() and hz.mean() < 0.04 and hz.max() < 0.1


def test_history_extrapolation_and_gap_filling():
    t = torch.arange(91).float()
    xy = torch.stack([t, torch.zeros(91)], -1).expand(3, -1, -1).clone()
    vel = torch.tensor([10.0, 0.0]).expand(3, 91, 2)
    heading = torch.zeros(3, 91)
    valid = torch.ones(3, 91, dtype=torch.bool)
    valid[0, :7] = False  # first valid at 7 -> extended to 5
    valid[1, :10] = False  # first valid at 10 -> extended to 5
    valid[2, 30:40] = False  # a gap, filled linearly
    xy_g, h_g, v_g, valid_g = fill_gaps(xy, heading, vel, valid)
    assert valid_g[2].all() and torch.allclose(xy_g[2, 30:40, 0], t[30:40])
    xy_e, _, valid_e = extrapolate_history(xy_g, h_g, v_g, valid_g)
    assert valid_e[0, 5:].all() and not valid_e[0, :5].any()
    assert valid_e[1, 5:].all() and not valid_e[1, :5].any()
    assert torch.allclose(xy_e[0, 5:7, 0], torch.tensor([5.0, 6.0]))  # 7 - 10 m/s * 0.2 s, 7 - 1
    assert torch.allclose(xy_e[1, 5:10, 0], torch.tensor([5.0, 6.0, 7.0, 8.0, 9.0]))


def test_prepared_tracks_decide_token_validity(scene, vocab):
    tok = tokenize(scene, vocab)
    v = tok.valid[0]
    assert v[0].all() and v[2, :11].all() and not v[2, 11:].any()  # valid up to index 55
    assert not v[1, :3].any() and v[1, 4:].all()  # first seen at 23 -> extended to 20; slot 3 = 15 -> 20
    assert not v[3, 0] and v[3, 1:].all()  # first seen at 10 -> extended to 5: slot 1 (5 -> 10) is valid
    assert tok.ttype[0].tolist() == [0, 0, 0, 0, 1, 2, 0, 0, 0, 0, 0, 0]


def test_no_reset_without_gap_filling_breaks_the_chain(vocab):
    xy, heading = random_tracks(1, seed=11)
    valid = torch.ones(1, 91, dtype=torch.bool)
    valid[0, 42:48] = False
    tok = tokenize(make_scenario(xy, heading, valid), vocab, interpolate=False)
    assert tok.valid[0, 0].tolist() == [True] * 8 + [False, False] + [True] * 8
    assert torch.equal(tok.pose[0, 0, 9], tok.gt_pose[0, 0, 9])  # reset to the log at index 50


def test_batched_tokenization_equals_per_scene(vocab):
    xy, heading = random_tracks(9, seed=5)
    a = make_scenario(xy[:4], heading[:4])
    b = make_scenario(xy[4:], heading[4:])
    both = tokenize(collate([a, b]), vocab)
    ta, tb = tokenize(a, vocab), tokenize(b, vocab)
    assert torch.equal(both.token[0, :4], ta.token[0]) and torch.equal(both.token[1], tb.token[0])
    assert torch.allclose(both.pose[1], tb.pose[0])
    assert not both.valid[0, 4].any()  # padded agent


def _brute_force_token(pose, target, ttype, vocab):
    """Reference: the summed corner distance to every token of the vocabulary, argmin (lowest id on ties)."""
    from grbo.geometry import box_corners, to_local

    box = vocab.box[ttype]
    local = to_local(target[:, :2], pose[:, :2], pose[:, 2])
    gt = box_corners(local, target[:, 2] - pose[:, 2], box[:, 0], box[:, 1])  # [N, 4, 2]
    ends = vocab.end_contour[ttype]  # [N, K, 4, 2]
    cost = (ends - gt[:, None]).norm(dim=-1).sum(-1)  # [N, K]
    return cost, cost.argmin(-1)


def test_pruned_best_token_finds_the_minimum_over_the_whole_vocabulary(vocab):
    """The centre-distance bound prunes the search; the chosen token still has the least cost of
    all K (random starts, targets from standing still to far beyond any token)."""
    g = torch.Generator().manual_seed(5)
    n = 3000
    pose = torch.cat([torch.rand(n, 2, generator=g) * 200 - 100, torch.rand(n, 1, generator=g) * 6 - 3], -1)
    scale = torch.tensor([0.0, 0.3, 3.0, 30.0])[torch.randint(0, 4, (n,), generator=g)]
    step = torch.randn(n, 3, generator=g) * torch.stack([scale, scale, scale / 10], -1)
    target = pose + step
    ttype = torch.randint(0, 3, (n,), generator=g)
    ours = best_token(pose, target, ttype, vocab)
    cost, ref = _brute_force_token(pose, target, ttype, vocab)
    picked = cost.gather(1, ours[:, None]).squeeze(1)
    assert torch.allclose(picked, cost.amin(-1), rtol=1e-5, atol=1e-5)
    assert (ours == ref).float().mean() > 0.999  # different only where two tokens tie to rounding
