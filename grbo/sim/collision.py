"""Oriented-box geometry for collisions: separating-axis overlap and signed box-box distance.

Boxes are 2D rectangles given by centre ``xy [..., 2]`` (scene frame, m), ``heading [...]``
(rad) and ``size [..., 2]`` (length along the heading, width). All functions are pure and
batched over leading dimensions; nothing depends on the device.

- ``box_signed_distance``: Euclidean distance between two rectangles when apart, minus the
  penetration depth (the smallest push along a separating axis) when they overlap. Touching
  boxes give 0.
- ``rounded_box_distance``: the WOSAC distance between boxes whose corners are rounded with a
  factor (0.7 in WOSAC): shrink both boxes by ``factor * min(l, w) / 2``, take the core distance,
  subtract both shrink amounts.
- ``pairwise_overlap``: all pairs of N boxes per step, with a bounding-circle broad phase, so a
  large scene pays the exact test only on candidate pairs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from grbo.geometry import box_corners

WOSAC_CORNER_ROUNDING = 0.7
_SMALL = 24  # up to this many boxes, pairwise_overlap tests all pairs exactly


def _point_box_distance(q_local: Tensor, half: Tensor) -> Tensor:
    """Distance from points to an axis-aligned box centred at 0 (0 inside).
    q_local [..., K, 2], half [..., 1, 2] -> [..., K]."""
    return torch.linalg.vector_norm(torch.clamp(q_local.abs() - half, min=0.0), dim=-1)


def _corners_in_frame(corners: Tensor, xy: Tensor, heading: Tensor) -> Tensor:
    """Corners [..., 4, 2] (scene frame) into the frame of a box pose xy [..., 2], heading [...]."""
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    d = corners - xy[..., None, :]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def box_signed_distance(
    xy_a: Tensor, heading_a: Tensor, size_a: Tensor, xy_b: Tensor, heading_b: Tensor, size_b: Tensor
) -> Tensor:
    """Signed distance between rectangles a and b (broadcastable batches) -> [...] metres.

    Positive: the Euclidean gap (for separated convex polygons it is attained at a vertex of one
    of them, so the 8 vertex-to-box distances suffice). Non-positive: the largest per-axis gap
    over the 4 box axes (separating-axis test), i.e. minus the penetration depth.
    """
    corners_a = box_corners(xy_a, heading_a, size_a[..., 0], size_a[..., 1])
    corners_b = box_corners(xy_b, heading_b, size_b[..., 0], size_b[..., 1])
    return corner_signed_distance(corners_a, xy_a, heading_a, size_a, corners_b, xy_b, heading_b, size_b)


def corner_signed_distance(
    corners_a: Tensor,
    xy_a: Tensor,
    heading_a: Tensor,
    size_a: Tensor,
    corners_b: Tensor,
    xy_b: Tensor,
    heading_b: Tensor,
    size_b: Tensor,
) -> Tensor:
    """``box_signed_distance`` with the corners [..., 4, 2] already computed (scene frame)."""
    half_a, half_b = (size_a / 2)[..., None, :], (size_b / 2)[..., None, :]
    b_in_a = _corners_in_frame(corners_b, xy_a, heading_a)  # [..., 4, 2]
    a_in_b = _corners_in_frame(corners_a, xy_b, heading_b)
    gap = torch.cat([_point_box_distance(b_in_a, half_a), _point_box_distance(a_in_b, half_b)], -1).amin(-1)
    # Per-axis gaps: the projection of the other box on each axis against [-half, half].
    axes_a = torch.maximum(b_in_a.amin(-2) - half_a[..., 0, :], -half_a[..., 0, :] - b_in_a.amax(-2))
    axes_b = torch.maximum(a_in_b.amin(-2) - half_b[..., 0, :], -half_b[..., 0, :] - a_in_b.amax(-2))
    sat = torch.cat([axes_a, axes_b], -1).amax(-1)
    return torch.where(sat > 0, gap, sat)


def rounded_box_distance(
    xy_a: Tensor,
    heading_a: Tensor,
    size_a: Tensor,
    xy_b: Tensor,
    heading_b: Tensor,
    size_b: Tensor,
    rounding: float = WOSAC_CORNER_ROUNDING,
) -> Tensor:
    """WOSAC signed distance between boxes with rounded corners (broadcastable) -> [...] m.

    Each box is shrunk on all sides by ``rounding * min(length, width) / 2``; the result is the
    core distance minus both shrink amounts (rounding 0: sharp boxes, 1: capsules).
    """
    shrink_a = torch.minimum(size_a[..., 0], size_a[..., 1]) * rounding / 2.0
    shrink_b = torch.minimum(size_b[..., 0], size_b[..., 1]) * rounding / 2.0
    core_a = size_a - 2.0 * shrink_a[..., None]
    core_b = size_b - 2.0 * shrink_b[..., None]
    return box_signed_distance(xy_a, heading_a, core_a, xy_b, heading_b, core_b) - shrink_a - shrink_b


def boxes_overlap(
    xy_a: Tensor, heading_a: Tensor, size_a: Tensor, xy_b: Tensor, heading_b: Tensor, size_b: Tensor
) -> Tensor:
    """Separating-axis overlap test (strict: touching boxes do not overlap) -> [...] bool."""
    corners_a = box_corners(xy_a, heading_a, size_a[..., 0], size_a[..., 1])
    corners_b = box_corners(xy_b, heading_b, size_b[..., 0], size_b[..., 1])
    half_a, half_b = size_a / 2, size_b / 2
    b_in_a = _corners_in_frame(corners_b, xy_a, heading_a)
    a_in_b = _corners_in_frame(corners_a, xy_b, heading_b)
    sep_a = (b_in_a.amin(-2) >= half_a) | (b_in_a.amax(-2) <= -half_a)
    sep_b = (a_in_b.amin(-2) >= half_b) | (a_in_b.amax(-2) <= -half_b)
    return ~(sep_a.any(-1) | sep_b.any(-1))


def pairwise_overlap(xy: Tensor, heading: Tensor, size: Tensor, valid: Tensor) -> Tensor:
    """Overlap of every pair of boxes at each step, with a broad phase.

    xy [..., N, 2], heading [..., N], size [..., N, 2] (or broadcastable), valid [..., N]
    -> [..., N, N] bool, symmetric, False on the diagonal and for invalid boxes. Pairs whose
    bounding circles (radius = half the diagonal) do not meet are rejected without the exact
    separating-axis test, which then runs only on the surviving pairs.
    """
    size = size.expand(*xy.shape[:-1], 2)
    n = xy.shape[-2]
    if n <= _SMALL:  # a broad phase does not pay off for a handful of boxes
        hit = boxes_overlap(
            xy[..., :, None, :],
            heading[..., :, None],
            size[..., :, None, :],
            xy[..., None, :, :],
            heading[..., None, :],
            size[..., None, :, :],
        )
        eye = torch.eye(n, dtype=torch.bool, device=xy.device)
        return hit & ~eye & valid[..., :, None] & valid[..., None, :]
    radius = torch.linalg.vector_norm(size, dim=-1) / 2
    centre_dist = torch.linalg.vector_norm(xy[..., :, None, :] - xy[..., None, :, :], dim=-1)
    near = centre_dist < radius[..., :, None] + radius[..., None, :]
    upper = torch.ones(n, n, dtype=torch.bool, device=xy.device).triu(1)
    cand = near & upper & valid[..., :, None] & valid[..., None, :]
    out = torch.zeros(cand.shape, dtype=torch.bool, device=xy.device)
    idx = cand.nonzero(as_tuple=True)  # (batch..., i, j)
    if idx[0].numel() == 0:
        return out
    batch, i, j = idx[:-2], idx[-2], idx[-1]
    hit = boxes_overlap(
        xy[(*batch, i)],
        heading[(*batch, i)],
        size[(*batch, i)],
        xy[(*batch, j)],
        heading[(*batch, j)],
        size[(*batch, j)],
    )
    out[idx] = hit
    return out | out.transpose(-1, -2)


def any_overlap(xy: Tensor, heading: Tensor, size: Tensor, valid: Tensor) -> Tensor:
    """Whether each box overlaps any other valid box. Shapes as ``pairwise_overlap`` -> [..., N]."""
    return pairwise_overlap(xy, heading, size, valid).any(-1)
