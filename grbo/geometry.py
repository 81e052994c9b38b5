"""Angles, frames and box corners: the one place rotation matrices are built.

All functions are pure, batched over leading dimensions, and device-agnostic.
Angles in radians, lengths in metres.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap to [-pi, pi). angle [...] -> [...]."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def rotation_matrix(heading: Tensor) -> Tensor:
    """heading [...] -> [..., 2, 2], columns are the local x and y axes in the outer frame."""
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def rotate(xy: Tensor, heading: Tensor) -> Tensor:
    """Rotate points by heading. xy [..., 2], heading broadcastable to xy[..., 0] -> [..., 2]."""
    c, s = torch.cos(heading), torch.sin(heading)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)


def to_local(xy_scene: Tensor, origin_xy: Tensor, origin_heading: Tensor) -> Tensor:
    """Scene-frame points into the frame of a pose. xy [..., 2], origin [..., 2], heading [...]."""
    return rotate(xy_scene - origin_xy, -origin_heading)


def to_scene(xy_local: Tensor, origin_xy: Tensor, origin_heading: Tensor) -> Tensor:
    """Inverse of ``to_local``."""
    return rotate(xy_local, origin_heading) + origin_xy


def box_corners(xy: Tensor, heading: Tensor, length: Tensor, width: Tensor) -> Tensor:
    """Corners of oriented boxes in the order left-front, right-front, right-back, left-back.

    xy [..., 2], heading [...], length [...], width [...] (broadcastable) -> [..., 4, 2].
    """
    hl, hw = length / 2, width / 2
    hl, hw = torch.broadcast_tensors(hl, hw)
    local = torch.stack(
        [torch.stack([hl, hw], -1), torch.stack([hl, -hw], -1),
         torch.stack([-hl, -hw], -1), torch.stack([-hl, hw], -1)], -2)
    return rotate(local, heading.unsqueeze(-1)) + xy.unsqueeze(-2)


def box_pose(corners: Tensor) -> tuple[Tensor, Tensor]:
    """Pose of a box from its corners [..., 4, 2]: centre = corner mean, heading from the left edge
    (left-front minus left-back). -> (xy [..., 2], heading [...])."""
    xy = corners.mean(-2)
    left = corners[..., 0, :] - corners[..., 3, :]
    return xy, torch.atan2(left[..., 1], left[..., 0])
