"""Model inputs: ``PolicyInputs`` (agents' token slots, map segments, goals) in a working frame.

The working frame is the scene frame moved to the SDC pose at step 10 (x forward, y left), so
the network sees coordinates of tens of metres rather than WOMD's thousands (float32 comfort).
``origin`` [B, 3] is that pose (x, y, heading) in the scene frame; ``to_scene`` maps back.
Token slots: 18 slots at 10 Hz indices 5, 10, ..., 90 (slot 0 and 1 are the history).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, NUM_HISTORY_SLOTS, AgentKind
from grbo.data.agent_rows import take_agent_rows
from grbo.data.scenario import Scenario
from grbo.geometry import to_local, to_scene, wrap_angle


@dataclass(frozen=True)
class PolicyInputs:
    """Everything ``SmartPolicy`` reads. Poses are (x, y, heading) in the working frame."""

    token: Tensor  # [B, A, T_slot] int64 token ids (index into the agent's type vocabulary)
    valid: Tensor  # [B, A, T_slot] bool, slot holds a real token
    pose: Tensor  # [B, A, T_slot, 3] float32, tokenized pose at the slot's end
    gt_pose: Tensor  # [B, A, T_slot, 3] float32, logged pose at the slot index (targets)
    gt_valid: Tensor  # [B, A, T_slot] bool
    ttype: Tensor  # [B, A] int64, vocabulary row (0 vehicle, 1 pedestrian, 2 cyclist)
    kind: Tensor  # [B, A] int64, AgentKind (OTHER included)
    size: Tensor  # [B, A, 3] float32, real length, width, height (shape embedding only)
    agent_mask: Tensor  # [B, A] bool, real (not padded) agents
    sim_mask: Tensor  # [B, A] bool, agents simulated in rollouts (valid at step 10)
    goal: Tensor  # [B, A, 2] float32, goal position in the working frame
    goal_valid: Tensor  # [B, A] bool
    map_xy: Tensor  # [B, S, 2] float32, segment start point
    map_heading: Tensor  # [B, S] float32, segment orientation
    map_shape: Tensor  # [B, S, P, 2] float32, segment points in the segment's own frame
    map_point_type: Tensor  # [B, S] int64 (10 classes)
    map_polygon: Tensor  # [B, S] int64 (4 classes)
    map_light: Tensor  # [B, S] int64 (5 classes, state at step 10)
    map_valid: Tensor  # [B, S] bool
    origin: Tensor  # [B, 3] float32, working frame pose in the scene frame

    @property
    def num_scenes(self) -> int:
        return self.token.shape[0]

    @property
    def num_agents(self) -> int:
        return self.token.shape[1]

    @property
    def num_slots(self) -> int:
        return self.token.shape[2]

    def to(self, device: torch.device | str) -> PolicyInputs:
        return self._map(lambda t: t.to(device))

    def repeat_interleave(self, g: int) -> PolicyInputs:
        """Each scene g times in a row (rows b*g .. b*g+g-1 are scene b)."""
        return self._map(lambda t: t.repeat_interleave(g, dim=0))

    def every(self, g: int) -> PolicyInputs:
        """Rows 0, g, 2g, ...: one row per scene of inputs repeated with ``repeat_interleave(g)``."""
        return self._map(lambda t: t[::g])

    def slots(self, n: int) -> PolicyInputs:
        """The first n token slots (for prefix recomputation)."""
        per_slot = ("token", "valid", "pose", "gt_pose", "gt_valid")
        return dataclasses.replace(self, **{k: getattr(self, k)[:, :, :n] for k in per_slot})

    def take_agents(self, idx: Tensor) -> PolicyInputs:
        """Agents ``idx`` [B, A'] (int64 per scene) of every scene, in that order."""
        def take(name: str, t: Tensor) -> Tensor:
            return t if name.startswith("map_") or name == "origin" else take_agent_rows(t, idx)
        return PolicyInputs(**{f.name: take(f.name, getattr(self, f.name)) for f in fields(self)})

    def _map(self, fn: Any) -> PolicyInputs:
        return PolicyInputs(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    # ---- frames -------------------------------------------------------------------------
    def to_working(self, pose_scene: Tensor) -> Tensor:
        """Scene-frame poses [B', A, ..., 3] -> working frame (B' a multiple of B: rows b*G+g)."""
        o = _origin_like(self.origin, pose_scene)
        xy = to_local(pose_scene[..., :2], o[..., :2], o[..., 2])
        return torch.cat([xy, wrap_angle(pose_scene[..., 2:] - o[..., 2:])], -1)

    def to_scene(self, pose_work: Tensor) -> Tensor:
        """Inverse of ``to_working``."""
        o = _origin_like(self.origin, pose_work)
        xy = to_scene(pose_work[..., :2], o[..., :2], o[..., 2])
        return torch.cat([xy, wrap_angle(pose_work[..., 2:] + o[..., 2:])], -1)

    def with_future(self, token: Tensor, pose_work: Tensor, valid: Tensor) -> PolicyInputs:
        """Inputs of G rollouts for teacher-forced re-scoring: self must already be expanded to
        B*G rows; token [B*G, A, 16], pose_work [B*G, A, 16, 3] (working frame), valid [B*G, A, 16]
        replace slots 2..17."""
        h = NUM_HISTORY_SLOTS
        return dataclasses.replace(
            self, token=torch.cat([self.token[:, :, :h], token], 2),
            pose=torch.cat([self.pose[:, :, :h], pose_work], 2),
            valid=torch.cat([self.valid[:, :, :h], valid], 2))


def _origin_like(origin: Tensor, pose: Tensor) -> Tensor:
    """origin [B, 3] broadcast to pose [B*G, ..., 3]."""
    g = pose.shape[0] // origin.shape[0]
    o = origin.repeat_interleave(g, 0) if g > 1 else origin
    return o.reshape(o.shape[0], *([1] * (pose.dim() - 2)), 3)


def working_origin(scn: Scenario) -> Tensor:
    """[B, 3] pose of the SDC at step 10 (else the first agent valid then; else zeros)."""
    a = scn.agents
    valid_now = a.valid[:, :, CURRENT_INDEX] & a.mask  # [B, A]
    pick = torch.where(a.is_sdc & valid_now, 2, 0) + valid_now.long()
    idx = pick.argmax(1)  # SDC first, then the first valid agent
    rows = torch.arange(a.xyz.shape[0], device=a.xyz.device)
    xy = a.xyz[rows, idx, CURRENT_INDEX, :2]
    heading = a.heading[rows, idx, CURRENT_INDEX]
    out = torch.cat([xy, heading.unsqueeze(-1)], -1)
    return torch.where(valid_now.any(1, keepdim=True), out, torch.zeros_like(out))


def last_valid_position(scn: Scenario) -> tuple[Tensor, Tensor]:
    """Default goal: each agent's last logged valid position. -> (xy [B, A, 2] scene, valid [B, A])."""
    a = scn.agents
    t = torch.arange(a.valid.shape[2], device=a.valid.device)
    last = torch.where(a.valid, t, -1).amax(2)  # [B, A]
    xy = a.xy.gather(2, last.clamp(min=0)[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    return xy, (last >= 0) & a.mask


def build_inputs(scn: Scenario, vocab: Any, tokens: Any = None, *,
                 goal: Tensor | None = None) -> PolicyInputs:
    """Tokenize a scene (or use ``tokens``, an ``AgentTokens``) and segment its map.

    scn: B scenes (scene frame); vocab: the ``MotionVocab`` the policy was trained with;
    goal [B, A, 2] scene-frame goal positions (default: each agent's last logged position).
    """
    from grbo.tokens import map_tokens, match  # imported here: model sits above tokens

    tok = tokens if tokens is not None else match.tokenize(scn, vocab)
    mp = map_tokens.segment_map(scn)
    origin = working_origin(scn)
    base = PolicyInputs(
        token=tok.token, valid=tok.valid, pose=tok.pose, gt_pose=tok.gt_pose, gt_valid=tok.gt_valid,
        ttype=tok.ttype, kind=scn.agents.kind, size=scn.agents.size, agent_mask=scn.agents.mask,
        sim_mask=scn.agents.sim_mask, goal=scn.agents.xy[:, :, 0], goal_valid=scn.agents.mask,
        map_xy=mp.xy, map_heading=mp.heading, map_shape=mp.shape, map_point_type=mp.point_type,
        map_polygon=mp.polygon_class, map_light=mp.light, map_valid=mp.valid, origin=origin)
    if goal is None:
        goal, goal_valid = last_valid_position(scn)
    else:
        goal_valid = scn.agents.mask
    zero = torch.zeros_like(goal[..., :1])
    map_pose = base.to_working(torch.cat([mp.xy, mp.heading.unsqueeze(-1)], -1))
    return dataclasses.replace(
        base, pose=base.to_working(tok.pose), gt_pose=base.to_working(tok.gt_pose),
        # as CAT-K: only agents valid at step 10 exist for the model (reference 1.1)
        valid=tok.valid & base.sim_mask.unsqueeze(-1),
        kind=scn.agents.kind.clamp(0, int(AgentKind.OTHER)),
        goal=base.to_working(torch.cat([goal, zero], -1))[..., :2], goal_valid=goal_valid,
        map_xy=map_pose[..., :2], map_heading=map_pose[..., 2])
