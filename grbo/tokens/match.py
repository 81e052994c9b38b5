"""Logged trajectories <-> motion tokens (reference sections 1.1, 2.2, 2.3, 2.5).

Token slot s (0 .. 17) covers steps 5s .. 5s + 5 and ends at index 5(s + 1); slots 0 and 1 are
history, index 10 is the current step. ``tokenize`` matches every slot from the *tokenized* pose of
the previous slot (so quantisation error never accumulates) and resets to the logged pose after an
invalid slot. Matching compares canonical boxes (``constants.CANONICAL_BOX``) by the sum of their 4
corner distances. All functions are batched over leading dimensions and device-agnostic; the only
Python loops run over time (91 steps for heading cleaning, 18 token slots for matching).

Poses are (x, y, heading) in the scene frame unless a name says ``_local``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from grbo.constants import DT, NUM_TOKEN_SLOTS, STEPS_PER_TOKEN
from grbo.data.scenario import Scenario
from grbo.geometry import box_corners, to_local, to_scene, wrap_angle
from grbo.tokens.vocab import MotionVocab, token_type

FLIP_THRESHOLD = 1.5  # rad; SMART original used 1.0
_CHUNK_ELEMS = 1 << 20  # rows x K x 4 corners per chunk of the matching cost (4 MB float32: stays in cache)


@dataclass(frozen=True)
class AgentTokens:
    """Tokenized agents. Slot s ends at step index 5(s + 1) (5, 10, ..., 90)."""

    token: Tensor  # [B, A, 18] int64 token ids (0 where not valid)
    valid: Tensor  # [B, A, 18] bool: the prepared track is valid at both 5s and 5(s + 1)
    pose: Tensor  # [B, A, 18, 3] tokenized pose at slot end; the prepared log pose where not valid
    gt_pose: Tensor  # [B, A, 18, 3] prepared log pose at slot end (training targets)
    gt_valid: Tensor  # [B, A, 18] bool: prepared track valid at slot end
    ttype: Tensor  # [B, A] int64 vocabulary row (0 vehicle, 1 pedestrian, 2 cyclist)
    start_pose: Tensor  # [B, A, 3] prepared log pose at index 0 (where slot 0 starts)

    def trajectory(self, vocab: MotionVocab) -> tuple[Tensor, Tensor]:
        """Detokenize every slot from the pose it was matched from.

        -> (traj [B, A, 90, 3] poses at step indices 1 .. 90, valid [B, A, 90] bool).
        """
        prev = torch.cat([self.start_pose.unsqueeze(2), self.pose[:, :, :-1]], 2)  # [B, A, 18, 3]
        steps = detokenize(prev, self.token, self.ttype.unsqueeze(-1).expand_as(self.token), vocab)
        b, a = self.token.shape[:2]
        valid = self.valid.unsqueeze(-1).expand(-1, -1, -1, STEPS_PER_TOKEN)
        return steps.reshape(b, a, -1, 3), valid.reshape(b, a, -1)


@dataclass(frozen=True)
class PreparedTracks:
    """Agent tracks made ready for tokenization (gaps filled, headings cleaned, history extended)."""

    xy: Tensor  # [B, A, T, 2] float32, scene frame
    heading: Tensor  # [B, A, T] float32, radians (not wrapped)
    valid: Tensor  # [B, A, T] bool

    @property
    def pose(self) -> Tensor:
        """[B, A, T, 3]."""
        return torch.cat([self.xy, self.heading.unsqueeze(-1)], -1)


# ---- track preparation -----------------------------------------------------------------------

def fill_gaps(xy: Tensor, heading: Tensor, velocity: Tensor,
              valid: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Linear interpolation inside each track's valid span (reference 1.1), so spans are contiguous.

    xy [..., T, 2], heading [..., T] (interpolated along the shorter arc), velocity [..., T, 2],
    valid [..., T] -> the same four, with steps between the first and last valid step made valid.
    """
    t_axis = torch.arange(valid.shape[-1], device=valid.device).expand_as(valid)
    prev = torch.where(valid, t_axis, -1).cummax(-1).values
    nxt = torch.where(valid, t_axis, valid.shape[-1]).flip(-1).cummin(-1).values.flip(-1)
    inside = ~valid & (prev >= 0) & (nxt < valid.shape[-1])
    if not bool(inside.any()):
        return xy, heading, velocity, valid
    p, n = prev.clamp(min=0), nxt.clamp(max=valid.shape[-1] - 1)
    w = ((t_axis - p).float() / (n - p).clamp(min=1).float()).unsqueeze(-1)

    def lerp(x: Tensor) -> Tensor:  # x [..., T, C]
        a = x.gather(-2, p.unsqueeze(-1).expand_as(x))
        b = x.gather(-2, n.unsqueeze(-1).expand_as(x))
        return torch.where(inside.unsqueeze(-1), a + w * (b - a), x)

    h_prev = heading.gather(-1, p)
    h_interp = h_prev + w.squeeze(-1) * wrap_angle(heading.gather(-1, n) - h_prev)
    return lerp(xy), torch.where(inside, h_interp, heading), lerp(velocity), valid | inside


def clean_heading(heading: Tensor, valid: Tensor, threshold: float = FLIP_THRESHOLD) -> Tensor:
    """Heading-flip fix (reference 2.3): along consecutive valid steps, a wrapped change larger than
    ``threshold`` rad replaces the later heading by the earlier one (so a flip propagates as a hold).

    heading [..., T], valid [..., T] -> [..., T].
    """
    h = list(heading.unbind(-1))
    for t in range(1, len(h)):
        flip = valid[..., t] & valid[..., t - 1] & (wrap_angle(h[t] - h[t - 1]).abs() > threshold)
        h[t] = torch.where(flip, h[t - 1], h[t])
    return torch.stack(h, -1)


def extrapolate_history(xy: Tensor, heading: Tensor, velocity: Tensor, valid: Tensor,
                        current_index: int = 10) -> tuple[Tensor, Tensor, Tensor]:
    """Grid alignment (reference 2.3): a track whose first valid step t is off the 5-step grid is
    extended back t mod 5 steps at constant velocity; one first seen exactly at ``current_index`` is
    extended 5 steps back so that it has a history token.

    xy [..., T, 2], heading [..., T], velocity [..., T, 2], valid [..., T] -> (xy, heading, valid).
    """
    any_valid = valid.any(-1)
    first = valid.long().argmax(-1)  # [...]
    n_back = first % STEPS_PER_TOKEN
    n_back = torch.where(first == current_index, torch.full_like(n_back, STEPS_PER_TOKEN), n_back)
    t_axis = torch.arange(valid.shape[-1], device=valid.device)
    k = first.unsqueeze(-1) - t_axis  # steps before the first valid one
    ext = any_valid.unsqueeze(-1) & (k >= 1) & (k <= n_back.unsqueeze(-1))
    idx = first.unsqueeze(-1)
    xy0 = xy.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, 2))  # [..., 1, 2]
    v0 = velocity.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, 2))
    h0 = heading.gather(-1, idx)
    xy_ext = xy0 - v0 * (k.unsqueeze(-1).float() * DT)
    xy = torch.where(ext.unsqueeze(-1), xy_ext, xy)
    heading = torch.where(ext, h0.expand_as(heading), heading)
    return xy, heading, valid | ext


def prepare_tracks(scn: Scenario, *, interpolate: bool = True, flip_threshold: float = FLIP_THRESHOLD,
                   extrapolate: bool = True) -> PreparedTracks:
    """Gap filling (1.1), heading cleaning and history extrapolation (2.3) of ``scn.agents``."""
    ag = scn.agents
    xy, heading, vel = ag.xyz[..., :2].float(), ag.heading.float(), ag.velocity.float()
    valid = ag.valid & ag.mask.unsqueeze(-1)
    if interpolate:
        xy, heading, vel, valid = fill_gaps(xy, heading, vel, valid)
    heading = clean_heading(heading, valid, flip_threshold)
    if extrapolate:
        xy, heading, valid = extrapolate_history(xy, heading, vel, valid)
    return PreparedTracks(xy, heading, valid)


# ---- token geometry ----------------------------------------------------------------------------

def _place(pose: Tensor, traj_local: Tensor) -> Tensor:
    """Token-frame poses into the scene frame. pose [..., 3], traj_local [..., P, 3] -> [..., P, 3]."""
    xy = to_scene(traj_local[..., :2], pose[..., None, :2], pose[..., None, 2])
    return torch.cat([xy, wrap_angle(pose[..., None, 2] + traj_local[..., 2]).unsqueeze(-1)], -1)


def end_poses(pose: Tensor, ttype: Tensor, vocab: MotionVocab) -> Tensor:
    """Where every token would end from ``pose``. pose [..., 3], ttype [...] -> [..., K, 3]."""
    return _place(pose, vocab.end_pose[ttype])


def detokenize(pose: Tensor, token: Tensor, ttype: Tensor, vocab: MotionVocab) -> Tensor:
    """The 5 next 10 Hz poses after applying ``token`` at ``pose`` (reference 2.5; the last one is the
    new current pose). pose [..., 3], token [...], ttype [...] -> [..., 5, 3]."""
    return _place(pose, vocab.traj[ttype, token][..., 1:, :])


def best_token(pose: Tensor, target: Tensor, ttype: Tensor, vocab: MotionVocab) -> Tensor:
    """The token whose final canonical box, placed at ``pose``, best matches the canonical box at
    ``target`` (minimum summed corner distance over the full vocabulary; ties -> lowest id).

    pose [..., 3], target [..., 3], ttype [...] -> [...] int64.

    Exact search with pruning: the summed distance of 4 corners is at least 4 x the distance of the
    boxes' centres (triangle inequality), so only the ``MATCH_CANDIDATES`` tokens of smallest bound
    are scored; a row whose best score is not clearly below the next bound is scored against the
    whole vocabulary.
    """
    shape = torch.broadcast_shapes(pose.shape[:-1], target.shape[:-1], ttype.shape)
    pose = pose.expand(*shape, 3).reshape(-1, 3)
    target = target.expand(*shape, 3).reshape(-1, 3)
    ttype = ttype.expand(shape).reshape(-1)
    box = vocab.box[ttype]  # [N, 2]
    xy_local = to_local(target[:, :2], pose[:, :2], pose[:, 2])
    gt = box_corners(xy_local, target[:, 2] - pose[:, 2], box[:, 0], box[:, 1])  # [N, 4, 2]
    ends = vocab.end_contour  # [3, K, 4, 2]
    centres = ends.mean(2)  # [3, K, 2]
    out = torch.zeros(gt.shape[0], dtype=torch.long, device=gt.device)
    m = min(MATCH_CANDIDATES, vocab.size - 1)
    for t in range(ends.shape[0]):  # per type
        idx = torch.nonzero(ttype == t).flatten()
        if idx.numel() == 0:
            continue
        g = gt.index_select(0, idx)  # [n, 4, 2]
        if m < 1:
            out[idx] = _full_match(ends[t], g)
            continue
        centre = centres[t]  # [K, 2]
        gc = g.mean(1)  # [n, 2]
        bound = 4 * torch.hypot(centre[:, 0] - gc[:, :1], centre[:, 1] - gc[:, 1:])  # [n, K]
        lb, cand = bound.topk(m + 1, dim=-1, largest=False, sorted=True)  # [n, m + 1]
        cand = cand[:, :m]
        cost = _corner_cost(ends[t][cand], g.unsqueeze(1))  # [n, m]
        best = cost.amin(-1, keepdim=True)
        tok = cand.masked_fill(cost != best, vocab.size).amin(-1)  # ties -> lowest id
        nxt = lb[:, m]
        unsure = best.squeeze(-1) >= nxt - (1e-5 + 1e-5 * nxt)  # float margin
        if bool(unsure.any()):
            tok[unsure] = _full_match(ends[t], g[unsure])
        out[idx] = tok
    return out.reshape(shape)


MATCH_CANDIDATES = 16  # tokens scored per row before the bound check of ``best_token``


def _corner_cost(ends: Tensor, g: Tensor) -> Tensor:
    """Summed corner distance, corners added in order: ends [..., 4, 2], g [..., 4, 2] -> [...]."""
    d = torch.hypot(ends[..., 0] - g[..., 0], ends[..., 1] - g[..., 1])  # [..., 4]
    return ((d[..., 0] + d[..., 1]) + d[..., 2]) + d[..., 3]


def _full_match(ends: Tensor, g: Tensor) -> Tensor:
    """Best token over the whole vocabulary: ends [K, 4, 2], g [n, 4, 2] -> [n] (ties -> lowest id)."""
    k = ends.shape[0]
    rows = max(1, _CHUNK_ELEMS // (k * 4))
    out = torch.zeros(g.shape[0], dtype=torch.long, device=g.device)
    for i in range(0, g.shape[0], rows):
        out[i:i + rows] = _corner_cost(ends.unsqueeze(0), g[i:i + rows].unsqueeze(1)).argmin(-1)
    return out


# ---- rolling matching ------------------------------------------------------------------------

def tokenize_tracks(tracks: PreparedTracks, ttype: Tensor, vocab: MotionVocab) -> AgentTokens:
    """Rolling matching (reference 2.2) of prepared tracks [B, A, T]; ttype [B, A]."""
    vocab = vocab.to(tracks.xy.device)
    gt = tracks.pose  # [B, A, T, 3]
    prev = gt[:, :, 0]
    tokens, valids, poses = [], [], []
    for s in range(NUM_TOKEN_SLOTS):
        t = STEPS_PER_TOKEN * (s + 1)
        ok = tracks.valid[:, :, t - STEPS_PER_TOKEN] & tracks.valid[:, :, t]
        tok = torch.zeros_like(ttype)
        tok[ok] = best_token(prev[ok], gt[:, :, t][ok], ttype[ok], vocab)  # only where matched
        end = detokenize(prev, tok, ttype, vocab)[..., -1, :]
        prev = torch.where(ok.unsqueeze(-1), end, gt[:, :, t])
        tokens.append(tok)
        valids.append(ok)
        poses.append(prev)
    idx = torch.arange(STEPS_PER_TOKEN, tracks.valid.shape[-1], STEPS_PER_TOKEN, device=gt.device)
    return AgentTokens(
        token=torch.stack(tokens, 2), valid=torch.stack(valids, 2), pose=torch.stack(poses, 2),
        gt_pose=gt[:, :, idx], gt_valid=tracks.valid[:, :, idx], ttype=ttype, start_pose=gt[:, :, 0])


def tokenize(scn: Scenario, vocab: MotionVocab | None = None, *, interpolate: bool = True,
             flip_threshold: float = FLIP_THRESHOLD, extrapolate: bool = True) -> AgentTokens:
    """Tokenize every agent of ``scn`` ([B, A] agents, 91 steps) -> AgentTokens with 18 slots.

    ``vocab`` defaults to the shipped vocabulary. Padded agents get valid=False everywhere.
    """
    vocab = MotionVocab.default(scn.device) if vocab is None else vocab
    tracks = prepare_tracks(scn, interpolate=interpolate, flip_threshold=flip_threshold,
                            extrapolate=extrapolate)
    return tokenize_tracks(tracks, token_type(scn.agents.kind), vocab)
