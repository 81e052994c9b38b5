"""Tokenizer round-trip error: how far tokenized / detokenized tracks lie from the log.

Errors are measured against the *logged* pose (before gap filling, cleaning and extrapolation) and
only at steps where the log is valid: at token ends (indices 5, 10, ..., 90, valid tokens only) and
at 10 Hz (indices 1 .. 90, every step of a valid token, detokenized from the pose it was matched
from). Heading errors are wrapped absolute differences in radians. By default only agents valid at
the current step are scored (those WOSAC simulates, reference 1.1); ``agents="all"`` scores all.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor

from grbo.constants import NUM_TOKEN_TYPES, STEPS_PER_TOKEN
from grbo.data.scenario import Scenario
from grbo.errors import ConfigError
from grbo.geometry import wrap_angle
from grbo.tokens.match import tokenize
from grbo.tokens.vocab import MotionVocab

TYPE_NAMES = ("vehicle", "pedestrian", "cyclist")


def scene_errors(scn: Scenario, vocab: MotionVocab, agents: str = "sim") -> dict[str, list[Tensor]]:
    """Per-step errors of one batch. -> {"end_pos", "end_head", "hz_pos", "hz_head", "end_type",
    "hz_type", "agent_type"} flat 1-D tensors (one entry per scored step / agent)."""
    if agents not in ("sim", "all"):
        raise ConfigError(f"agents={agents!r}: expected 'sim' or 'all'")
    ag = scn.agents
    chosen = ag.sim_mask if agents == "sim" else ag.mask  # [B, A]
    tok = tokenize(scn, vocab)
    log_pose = torch.cat([ag.xyz[..., :2], ag.heading.unsqueeze(-1)], -1)  # [B, A, T, 3]
    log_valid = ag.valid & chosen.unsqueeze(-1)
    idx = torch.arange(STEPS_PER_TOKEN, log_pose.shape[2], STEPS_PER_TOKEN, device=scn.device)
    end_ok = tok.valid & log_valid[:, :, idx]
    traj, hz_valid = tok.trajectory(vocab)  # steps 1 .. 90
    hz_ok = hz_valid & log_valid[:, :, 1:]
    out: dict[str, list[Tensor]] = {}
    for name, pose, ref, ok in (("end", tok.pose, log_pose[:, :, idx], end_ok),
                                ("hz", traj, log_pose[:, :, 1:], hz_ok)):
        out[f"{name}_pos"] = [(pose[..., :2] - ref[..., :2]).norm(dim=-1)[ok]]
        out[f"{name}_head"] = [wrap_angle(pose[..., 2] - ref[..., 2]).abs()[ok]]
        out[f"{name}_type"] = [tok.ttype.unsqueeze(-1).expand_as(ok)[ok]]
    counts = [tok.token[end_ok & (tok.ttype.unsqueeze(-1) == t)] for t in range(NUM_TOKEN_TYPES)]
    out["token_ids"] = counts
    out["agent_type"] = [tok.ttype[chosen]]
    return out


def _stats(x: Tensor) -> dict[str, float]:
    if x.numel() == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    x = x.double()
    return {"mean": x.mean().item(), "median": x.median().item(), "p95": torch.quantile(x, 0.95).item(),
            "max": x.max().item()}


def roundtrip(scenes: Iterable[Scenario], vocab: MotionVocab, agents: str = "sim") -> dict:
    """Round-trip statistics per agent type over all ``scenes``.

    -> {"vehicle": {"agents", "tokens", "distinct_tokens", "end_pos_m": {mean, median, p95, max},
    "end_heading_rad": {...}, "hz_pos_m": {...}, "hz_heading_rad": {...}}, "pedestrian": ..., "cyclist": ...,
    "num_scenes"}.
    """
    acc: dict[str, list[Tensor]] = {}
    num_scenes = 0
    for scn in scenes:
        num_scenes += scn.num_scenes
        for k, v in scene_errors(scn, vocab.to(scn.device), agents).items():
            if k == "token_ids":
                for t in range(NUM_TOKEN_TYPES):
                    acc.setdefault(f"ids{t}", []).append(v[t].cpu())
            else:
                acc.setdefault(k, []).extend(x.cpu() for x in v)
    if num_scenes == 0:
        raise ConfigError("roundtrip: no scenes given")
    cat = {k: torch.cat(v) for k, v in acc.items()}
    result: dict = {"num_scenes": num_scenes, "agents": agents, "vocab_size": vocab.size}
    for t, name in enumerate(TYPE_NAMES):
        e, h = cat["end_type"] == t, cat["hz_type"] == t
        result[name] = {
            "agents": int((cat["agent_type"] == t).sum()), "tokens": int(e.sum()),
            "distinct_tokens": int(cat[f"ids{t}"].unique().numel()),
            "end_pos_m": _stats(cat["end_pos"][e]), "end_heading_rad": _stats(cat["end_head"][e]),
            "hz_pos_m": _stats(cat["hz_pos"][h]), "hz_heading_rad": _stats(cat["hz_head"][h])}
    return result


def format_table(result: dict) -> str:
    """Markdown table of a ``roundtrip`` result."""
    lines = ["| type | agents | tokens | distinct | end pos mean / p95 / max (m) "
             "| end heading mean / p95 (rad) | 10 Hz pos mean / p95 (m) | 10 Hz heading mean / p95 (rad) |",
             "|---|--:|--:|--:|---|---|---|---|"]
    for name in TYPE_NAMES:
        r = result[name]
        ep, eh, hp, hh = r["end_pos_m"], r["end_heading_rad"], r["hz_pos_m"], r["hz_heading_rad"]
        lines.append(f"| {name} | {r['agents']} | {r['tokens']} | {r['distinct_tokens']} | "
                     f"{ep['mean']:.4f} / {ep['p95']:.4f} / {ep['max']:.3f} | "
                     f"{eh['mean']:.4f} / {eh['p95']:.4f} | "
                     f"{hp['mean']:.4f} / {hp['p95']:.4f} | {hh['mean']:.4f} / {hh['p95']:.4f} |")
    return "\n".join(lines)
