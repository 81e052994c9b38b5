"""Hand-computed oriented-box cases for grbo.sim.collision."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.sim.collision import (
    any_overlap,
    box_signed_distance,
    boxes_overlap,
    pairwise_overlap,
    rounded_box_distance,
)


def t(*v):
    return torch.tensor(v, dtype=torch.float64)


def test_touching_boxes_have_zero_distance_and_do_not_overlap():
    # two 4 x 2 boxes side by side along x: a spans x in [-2, 2], b spans [2, 6]
    d = box_signed_distance(t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(4.0, 0.0), t(0.0), t(4.0, 2.0))
    assert d.item() == pytest.approx(0.0, abs=1e-12)
    assert not boxes_overlap(t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(4.0, 0.0), t(0.0), t(4.0, 2.0)).item()


def test_separated_and_overlapping_axis_aligned():
    # gap of 1 m along x; then 0.5 m penetration along y
    assert box_signed_distance(
        t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(5.0, 0.0), t(0.0), t(4.0, 2.0)
    ).item() == pytest.approx(1.0)
    assert box_signed_distance(
        t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(0.0, 1.5), t(0.0), t(4.0, 2.0)
    ).item() == pytest.approx(-0.5)
    # corner-to-corner: b offset by (5, 3) -> closest corners (2, 1) and (3, 2): sqrt(2)
    assert box_signed_distance(
        t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(5.0, 3.0), t(0.0), t(4.0, 2.0)
    ).item() == pytest.approx(math.sqrt(2.0))


def test_rotated_45_degrees():
    # a unit square rotated by 45 deg has a corner at x = sqrt(2)/2 from its centre;
    # an axis-aligned unit square whose left side is at x = 2 is 2 - sqrt(2)/2 away
    d = box_signed_distance(t(0.0, 0.0), t(math.pi / 4), t(1.0, 1.0), t(2.5, 0.0), t(0.0), t(1.0, 1.0))
    assert d.item() == pytest.approx(2.0 - math.sqrt(2) / 2)
    # moved to x = 1.0 (left side at 0.5): the corner penetrates by sqrt(2)/2 - 0.5
    d = box_signed_distance(t(0.0, 0.0), t(math.pi / 4), t(1.0, 1.0), t(1.0, 0.0), t(0.0), t(1.0, 1.0))
    assert d.item() == pytest.approx(-(math.sqrt(2) / 2 - 0.5))
    # SAT: the rotated square's bounding box overlaps but the boxes do not (corner gap)
    far = t(0.0, 0.0), t(math.pi / 4), t(1.0, 1.0), t(1.2, 1.2), t(0.0), t(1.0, 1.0)
    assert not boxes_overlap(*far).item()
    assert box_signed_distance(*far).item() > 0


def test_rounded_distance_subtracts_the_shrink():
    # 4 x 2 boxes 1 m apart: shrink = 0.7 * 2 / 2 = 0.7 each; the core boxes are 2.4 m apart
    d = rounded_box_distance(t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(5.0, 0.0), t(0.0), t(4.0, 2.0))
    assert d.item() == pytest.approx(1.0)
    # diagonal neighbours: the rounded corners are farther apart than the sharp ones
    sharp = box_signed_distance(t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(5.0, 3.0), t(0.0), t(4.0, 2.0))
    rounded = rounded_box_distance(t(0.0, 0.0), t(0.0), t(4.0, 2.0), t(5.0, 3.0), t(0.0), t(4.0, 2.0))
    core_gap = math.hypot(5.0 - 2 * 1.3, 3.0 - 2 * 0.3)
    assert rounded.item() == pytest.approx(core_gap - 1.4) and rounded.item() > sharp.item()


def test_pairwise_overlap_broad_phase_matches_exact_all_pairs():
    g = torch.Generator().manual_seed(0)
    n = 60  # above the all-pairs threshold, so the broad phase runs
    xy = torch.rand(2, 3, n, 2, generator=g) * 40
    heading = torch.rand(2, 3, n, generator=g) * 6.28
    size = torch.rand(n, 2, generator=g) * 4 + 0.5
    valid = torch.rand(2, 3, n, generator=g) > 0.1
    got = pairwise_overlap(xy, heading, size, valid)
    exact = boxes_overlap(
        xy[..., :, None, :],
        heading[..., :, None],
        size[:, None, :],
        xy[..., None, :, :],
        heading[..., None, :],
        size[None, :, :],
    )
    eye = torch.eye(n, dtype=torch.bool)
    exact = exact & ~eye & valid[..., :, None] & valid[..., None, :]
    assert torch.equal(got, exact) and got.any()
    assert torch.equal(any_overlap(xy, heading, size, valid), exact.any(-1))


def test_small_scenes_take_the_all_pairs_path_with_the_same_answer():
    xy = torch.tensor([[0.0, 0.0], [3.9, 0.0], [4.0, 10.0], [20.0, 0.0]])
    heading = torch.tensor([0.0, 0.0, 0.0, math.pi / 4])
    size = torch.tensor([[4.0, 2.0]]).expand(4, 2)
    valid = torch.tensor([True, True, True, False])
    got = pairwise_overlap(xy, heading, size, valid)
    assert got.nonzero().tolist() == [[0, 1], [1, 0]]
