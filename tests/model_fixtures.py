"""Synthetic fixtures for the model tests: a tiny random motion vocabulary and policy inputs
built in code (no tokens module or data needed)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from grbo.constants import CANONICAL_BOX, NUM_TOKEN_SLOTS
from grbo.geometry import box_corners
from grbo.model.inputs import PolicyInputs
from grbo.sim.rollout import advance


def tiny_vocab(k: int = 32, seed: int = 0) -> SimpleNamespace:
    """K tokens per type: constant speed and yaw rate over 0.5 s; token 0 is stationary.
    traj [3, K, 6, 3], contour [3, K, 6, 4, 2] (canonical boxes)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 0.5, 6)
    trajs, contours = [], []
    for ty, vmax in enumerate((15.0, 2.5, 8.0)):
        speed = torch.rand(k, generator=g) * vmax
        yaw = (torch.rand(k, generator=g) - 0.5) * 0.8
        speed[0], yaw[0] = 0.0, 0.0
        heading = yaw[:, None] * t  # [K, 6]
        # integrate a unicycle exactly enough with fine steps
        x = torch.cumsum(speed[:, None] * torch.cos(heading) * 0.1, 1) - speed[:, None] * 0.1
        y = (torch.cumsum(speed[:, None] * torch.sin(heading) * 0.1, 1)
             - speed[:, None] * 0.1 * torch.sin(heading[:, :1]))
        traj = torch.stack([x, y, heading], -1)
        traj[:, 0] = 0.0
        length, width = CANONICAL_BOX[ty]
        contours.append(box_corners(traj[..., :2], traj[..., 2], torch.tensor(length), torch.tensor(width)))
        trajs.append(traj)
    return SimpleNamespace(traj=torch.stack(trajs), contour=torch.stack(contours), meta={"synthetic": True},
                           size=k)


def synthetic_inputs(vocab: SimpleNamespace, *, num_scenes: int = 1, num_agents: int = 6,
                     num_segments: int = 40, seed: int = 0, extent: float = 30.0,
                     num_padded: int = 0) -> PolicyInputs:
    """B scenes of agents driving random tokens, on a random set of map segments. The last
    ``num_padded`` agents of every scene are padding (agent_mask False)."""
    g = torch.Generator().manual_seed(seed)
    b, a, s, k = num_scenes, num_agents, num_segments, vocab.traj.shape[1]
    ttype = torch.randint(0, 3, (b, a), generator=g)
    token = torch.randint(0, k, (b, a, NUM_TOKEN_SLOTS), generator=g)
    start = torch.cat([(torch.rand(b, a, 2, generator=g) - 0.5) * 2 * extent,
                       (torch.rand(b, a, 1, generator=g) - 0.5) * 2 * math.pi], -1)
    poses, pose = [], start
    for i in range(NUM_TOKEN_SLOTS):
        pose = advance(pose, ttype, token[:, :, i], vocab.traj)[..., -1, :]
        poses.append(pose)
    pose = torch.stack(poses, 2)
    valid = torch.ones(b, a, NUM_TOKEN_SLOTS, dtype=torch.bool)
    valid[:, 0, 0] = False  # agent 0 appears at step 10 only
    mask = torch.ones(b, a, dtype=torch.bool)
    if num_padded:
        mask[:, a - num_padded:] = False
        valid[:, a - num_padded:] = False
    if a > 2:
        valid[:, 2, 1:] = False  # agent 2 leaves after slot 0 (not simulated)
    map_heading = (torch.rand(b, s, generator=g) - 0.5) * 2 * math.pi
    shape_x = torch.linspace(0, 5, 11).expand(b, s, 11)
    return PolicyInputs(
        token=token, valid=valid, pose=pose, gt_pose=pose + 0.1 * torch.randn(pose.shape, generator=g),
        gt_valid=valid.clone(), ttype=ttype, kind=ttype.clone(), size=torch.rand(b, a, 3, generator=g) + 1,
        agent_mask=mask, sim_mask=valid[:, :, 1] & mask, goal=pose[:, :, -1, :2], goal_valid=mask.clone(),
        map_xy=(torch.rand(b, s, 2, generator=g) - 0.5) * 2 * extent, map_heading=map_heading,
        map_shape=torch.stack([shape_x, 0.1 * torch.randn(b, s, 11, generator=g)], -1),
        map_point_type=torch.randint(0, 10, (b, s), generator=g),
        map_polygon=torch.randint(0, 4, (b, s), generator=g), map_light=torch.randint(0, 5, (b, s), generator=g),
        map_valid=torch.rand(b, s, generator=g) > 0.1, origin=torch.tensor([[100.0, -50.0, 0.3]]).expand(b, 3))


def permute_agents(inp: PolicyInputs, perm: torch.Tensor) -> PolicyInputs:
    """The same scenes with the agent axis reordered by ``perm`` [A]."""
    import dataclasses

    per_agent = {f.name for f in dataclasses.fields(inp) if not f.name.startswith("map_") and f.name != "origin"}
    return dataclasses.replace(inp, **{k: getattr(inp, k)[:, perm] for k in per_agent})


def small_config(k: int = 32, **kw):
    """A nano-shaped config for fast tests (K tokens, dropout off)."""
    from grbo.model.config import ModelConfig

    return ModelConfig.preset("nano", vocab_size=k, dropout=0.0, **kw)


def shared_dir():
    from pathlib import Path

    return Path(__file__).resolve().parents[2] / "shared"
