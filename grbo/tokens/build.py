"""Build a motion-token vocabulary by k-disk clustering of 0.5 s box contours (reference 2.1).

Samples: from every agent (vehicle, pedestrian, cyclist; OTHER is skipped) with at least
``min_valid_steps`` logged steps, the 6-point windows starting at t = 0, 5, ..., 85 whose end points
are valid (after gap filling and heading cleaning, so the whole window is valid), each expressed in
the frame of its first pose. Near-duplicates are skipped (windows that agree on a ``dedup`` grid);
at most ``max_samples`` per type are kept (a seeded random subset).

k-disk, per type: the first centre is the stationary (all-zero) sample; later centres are drawn
uniformly among the samples not yet covered. A disk holds every uncovered sample whose final
canonical box lies within ``tol`` metres mean corner distance of the centre's final box; the token is
the mean trajectory of the disk (circular mean for heading), and the disk leaves the pool. Token 0
is kept exactly stationary (not its disk mean), so that a parked agent can stay exactly still.

The data gives at most ``(1 - reserve) * size`` tokens (``reserve`` = 1/4 by default). The rest, and
everything left when the pool runs out first (small data, rare types), is filled according to
``fill``: ``"kinematic"`` (default) continues the k-disk over synthetic constant-acceleration,
constant-yaw-rate windows of the type's plausible range, skipping any within ``tol`` of a token
already made, so the vocabulary also covers states the data never showed (faster, reversing, sharper
turns: states a policy may visit in closed loop); ``"repeat"`` (needs ``reserve=0``) pads with
copies of the stationary token (never chosen by matching, since ties go to the lowest id). The
vocabulary's ``meta`` records how many tokens came from data (``num_data_tokens``) and from the
kinematic fill (``num_fill_tokens``) per type.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from grbo.constants import NUM_TOKEN_TYPES, STEPS_PER_TOKEN
from grbo.data.scenario import Scenario
from grbo.errors import ConfigError
from grbo.geometry import to_local, wrap_angle
from grbo.tokens.match import FLIP_THRESHOLD, prepare_tracks
from grbo.tokens.vocab import NUM_TOKEN_POINTS, MotionVocab, canonical_box

TYPE_NAMES = ("vehicle", "pedestrian", "cyclist")
FILL_MODES = ("kinematic", "repeat")


@dataclass(frozen=True)
class BuildConfig:
    """Options of ``build_vocab`` (defaults follow CAT-K's ``agent_vocab_555_s2``)."""

    size: int = 2048  # K tokens per type
    tol: tuple[float, float, float] = (0.05, 0.05, 0.05)  # disk radius (m, mean corner distance) per type
    min_valid_steps: int = 30  # agents with fewer logged steps give no samples
    max_samples: int = 204_800  # per type, after de-duplication
    dedup: float = 0.01  # grid (m, rad) on which two windows count as duplicates; 0 disables
    fill: str = "kinematic"  # what to do when the pool runs out: "kinematic" or "repeat"
    reserve: float = 0.25  # share of K kept for kinematic tokens even if the data could fill it all
    fill_pool: int = 100_000  # synthetic windows drawn per type for the kinematic fill
    seed: int = 2
    flip_threshold: float = FLIP_THRESHOLD

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ConfigError(f"vocabulary size={self.size}: need >= 1")
        if len(self.tol) != NUM_TOKEN_TYPES or min(self.tol) <= 0:
            raise ConfigError(f"tol={self.tol}: need 3 positive values (vehicle, pedestrian, cyclist)")
        if self.fill not in FILL_MODES:
            raise ConfigError(f"fill={self.fill!r}: expected one of {FILL_MODES}")
        if not 0.0 <= self.reserve < 1.0 or (self.reserve > 0 and self.fill != "kinematic"):
            raise ConfigError(f"reserve={self.reserve}: need 0 <= reserve < 1, and fill='kinematic' if > 0")
        if self.min_valid_steps < 2 or self.max_samples < 1:
            raise ConfigError(f"min_valid_steps={self.min_valid_steps}, max_samples={self.max_samples}: "
                              f"need >= 2 and >= 1")


# ---- samples ---------------------------------------------------------------------------------

def scene_windows(scn: Scenario, min_valid_steps: int = 30,
                  flip_threshold: float = FLIP_THRESHOLD) -> list[np.ndarray]:
    """Token-length windows of every agent of ``scn`` -> per type [N_i, 6, 3] float32 (x, y, heading
    in the frame of the window's first pose)."""
    tracks = prepare_tracks(scn, interpolate=True, flip_threshold=flip_threshold, extrapolate=False)
    ag = scn.agents
    keep = ag.mask & ((ag.valid & ag.mask.unsqueeze(-1)).sum(-1) >= min_valid_steps)  # [B, A]
    dev = tracks.xy.device
    starts = torch.arange(0, tracks.valid.shape[-1] - STEPS_PER_TOKEN, STEPS_PER_TOKEN, device=dev)  # 0 .. 85
    win = starts.unsqueeze(-1) + torch.arange(NUM_TOKEN_POINTS, device=dev)  # [W, 6]
    xy, heading = tracks.xy[:, :, win], tracks.heading[:, :, win]  # [B, A, W, 6, (2)]
    ok = keep.unsqueeze(-1) & tracks.valid[:, :, starts] & tracks.valid[:, :, starts + STEPS_PER_TOKEN]
    xy_local = to_local(xy, xy[..., :1, :], heading[..., :1])
    h_local = wrap_angle(heading - heading[..., :1])
    sample = torch.cat([xy_local, h_local.unsqueeze(-1)], -1)  # [B, A, W, 6, 3]
    kind = ag.kind.unsqueeze(-1).expand_as(ok)
    return [sample[ok & (kind == t)].cpu().numpy().astype(np.float32) for t in range(NUM_TOKEN_TYPES)]


def deduplicate(samples: np.ndarray, grid: float) -> np.ndarray:
    """Drop windows that agree with an earlier one on a ``grid`` lattice. [N, 6, 3] -> [N', 6, 3]."""
    if grid <= 0 or len(samples) == 0:
        return samples
    keys = np.round(samples[:, 1:].reshape(len(samples), -1) / grid).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return samples[np.sort(first)]


def kinematic_windows(ttype: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Synthetic windows of constant acceleration, yaw rate and slip angle over the type's plausible
    range (vehicle / pedestrian / cyclist). -> [n, 6, 3] float32 in the start frame."""
    # speed range (m/s), |accel| (m/s^2), |yaw rate| (rad/s), |lateral accel| (m/s^2), |slip| (rad)
    v_lo, v_hi, a_max, w_max, lat_max, slip_max = {
        0: (-6.0, 32.0, 8.0, 1.2, 9.0, 0.05), 1: (0.0, 4.5, 3.0, 3.0, 6.0, np.pi),
        2: (-1.0, 16.0, 4.0, 1.5, 6.0, 0.15)}[ttype]
    # Speed uniform; accel, yaw rate and slip peaked at zero (most motion is near-straight and steady).
    v0 = rng.uniform(v_lo, v_hi, n)
    accel = np.clip(rng.normal(0.0, a_max / 3, n), -a_max, a_max)
    w_lim = np.minimum(w_max, lat_max / np.maximum(np.abs(v0), 0.5))
    yaw_rate = np.clip(rng.normal(0.0, 0.4, n), -1.0, 1.0) * w_lim
    slip = np.clip(rng.normal(0.0, slip_max / 2, n), -slip_max, slip_max)
    sub = 4  # midpoint-rule sub-steps per 0.1 s (error well below a millimetre)
    dt = np.float32(0.1 / sub)
    t_mid = ((np.arange(STEPS_PER_TOKEN * sub, dtype=np.float32) + 0.5) * dt)[None]
    v0, accel = v0.astype(np.float32)[:, None], accel.astype(np.float32)[:, None]
    yaw_rate, slip = yaw_rate.astype(np.float32)[:, None], slip.astype(np.float32)[:, None]
    speed = v0 + accel * t_mid
    speed = np.where(v0 >= 0, np.maximum(speed, 0.0), np.minimum(speed, 0.0))  # no reversal
    course = yaw_rate * t_mid + slip
    step = speed * dt
    xy = np.stack([np.cumsum(np.cos(course) * step, 1), np.cumsum(np.sin(course) * step, 1)], -1)
    xy = xy[:, sub - 1::sub]
    heading = yaw_rate * (np.arange(1, STEPS_PER_TOKEN + 1, dtype=np.float32) * 0.1)[None]
    out = np.zeros((n, NUM_TOKEN_POINTS, 3), np.float32)
    out[:, 1:, :2] = xy
    out[:, 1:, 2] = heading
    return out


# ---- k-disk ----------------------------------------------------------------------------------

def _end_corners(samples: np.ndarray, length: float, width: float) -> np.ndarray:
    """Canonical box corners at the last pose. [N, 6, 3] -> [N, 4, 2]."""
    x, y, h = samples[:, -1, 0], samples[:, -1, 1], samples[:, -1, 2]
    local = np.array([[length / 2, width / 2], [length / 2, -width / 2],
                      [-length / 2, -width / 2], [-length / 2, width / 2]], np.float32)
    c, s = np.cos(h)[:, None], np.sin(h)[:, None]
    return np.stack([c * local[:, 0] - s * local[:, 1] + x[:, None],
                     s * local[:, 0] + c * local[:, 1] + y[:, None]], -1)


class _DiskPool:
    """Samples sorted by final-box centre x, so that a disk query scans only |dx| <= tol (the centre
    distance never exceeds the mean corner distance)."""

    def __init__(self, samples: np.ndarray, corners: np.ndarray, tol: float):
        order = np.argsort(corners[:, :, 0].mean(1), kind="stable")
        self.samples, self.corners, self.tol = samples[order], corners[order], tol
        self.cx = self.corners[:, :, 0].mean(1)
        self.alive = np.ones(len(order), bool)

    def disk(self, centre: np.ndarray) -> np.ndarray:
        """Indices of alive samples within tol of the box corners ``centre`` [4, 2]."""
        cx = centre[:, 0].mean()
        lo, hi = np.searchsorted(self.cx, [cx - self.tol, cx + self.tol + 1e-9])
        diff = self.corners[lo:hi] - centre
        d = np.sqrt((diff * diff).sum(-1)).mean(-1)
        return lo + np.flatnonzero(self.alive[lo:hi] & (d <= self.tol))

    def take(self, idx: np.ndarray) -> np.ndarray:
        """Remove ``idx`` from the pool and return their mean trajectory [6, 3]."""
        self.alive[idx] = False
        s = self.samples[idx]
        mean = s.mean(0)
        mean[:, 2] = np.arctan2(np.sin(s[:, :, 2]).mean(0), np.cos(s[:, :, 2]).mean(0))
        return mean


def kdisk(samples: np.ndarray, k: int, tol: float, box: tuple[float, float], rng: np.random.Generator,
          *, stationary_first: bool = True, avoid: np.ndarray | None = None) -> np.ndarray:
    """k-disk clustering of windows [N, 6, 3] -> up to k tokens [k', 6, 3] (k' < k if the pool runs
    out). ``avoid`` [J, 6, 3]: tokens already made; samples within tol of them are removed first."""
    samples = np.asarray(samples, np.float32)
    if stationary_first:
        samples = np.concatenate([np.zeros((1, NUM_TOKEN_POINTS, 3), np.float32), samples])
    pool = _DiskPool(samples, _end_corners(samples, *box), tol)
    if avoid is not None:
        for c in _end_corners(np.asarray(avoid, np.float32), *box):
            pool.alive[pool.disk(c)] = False
    order = rng.permutation(len(samples))
    if stationary_first:  # the zero sample sits where its centre x = 0 sorts; draw it first
        zero = int(np.flatnonzero((pool.samples == 0).all((1, 2)))[0])
        order = np.concatenate([[zero], order[order != zero]])
    tokens, ptr = [], 0
    while len(tokens) < k:
        while ptr < len(order) and not pool.alive[order[ptr]]:
            ptr += 1
        if ptr == len(order):
            break
        c = order[ptr]
        mean = pool.take(pool.disk(pool.corners[c]))
        # the stationary token stays exactly zero (a parked agent stays put), the others are disk means
        tokens.append(np.zeros_like(mean) if stationary_first and not tokens else mean)
    return np.stack(tokens) if tokens else np.zeros((0, NUM_TOKEN_POINTS, 3), np.float32)


# ---- the whole build ---------------------------------------------------------------------------

def build_vocab(scenes: Iterable[Scenario], cfg: BuildConfig = BuildConfig(),
                sources: list[str] | None = None) -> MotionVocab:
    """Collect windows from ``scenes`` (each a Scenario, B >= 1) and cluster them per type."""
    t0 = time.perf_counter()
    per_type: list[list[np.ndarray]] = [[] for _ in range(NUM_TOKEN_TYPES)]
    num_scenes = 0
    for scn in scenes:
        num_scenes += scn.num_scenes
        for t, w in enumerate(scene_windows(scn, cfg.min_valid_steps, cfg.flip_threshold)):
            per_type[t].append(w)
    if num_scenes == 0:
        raise ConfigError("build_vocab: no scenes given")
    return build_from_windows([np.concatenate(w) if w else np.zeros((0, 6, 3), np.float32) for w in per_type],
                              cfg, {"num_scenes": num_scenes, "sources": list(sources or []),
                                    "collect_seconds": round(time.perf_counter() - t0, 3)})


def build_from_windows(windows: list[np.ndarray], cfg: BuildConfig = BuildConfig(),
                       meta: dict | None = None) -> MotionVocab:
    """Cluster per-type windows (list of 3 arrays [N_i, 6, 3]) into a vocabulary of cfg.size tokens."""
    t0 = time.perf_counter()
    box = canonical_box().tolist()
    rows, n_data, n_fill, n_samples = [], [], [], []
    for t in range(NUM_TOKEN_TYPES):
        rng = np.random.default_rng(cfg.seed + 1000 * t)
        w = deduplicate(np.asarray(windows[t], np.float32), cfg.dedup)
        if len(w) > cfg.max_samples:
            w = w[np.sort(rng.choice(len(w), cfg.max_samples, replace=False))]
        n_samples.append(len(w))
        tokens = kdisk(w, cfg.size - int(round(cfg.reserve * cfg.size)), cfg.tol[t], tuple(box[t]), rng)
        n_data.append(len(tokens))
        if len(tokens) < cfg.size and cfg.fill == "kinematic":
            extra = kdisk(kinematic_windows(t, cfg.fill_pool, rng), cfg.size - len(tokens), cfg.tol[t],
                          tuple(box[t]), rng, stationary_first=False, avoid=tokens)
            tokens = np.concatenate([tokens, extra])
        n_fill.append(len(tokens) - n_data[-1])
        if len(tokens) < cfg.size:  # pad with the stationary token (ties in matching go to id 0)
            tokens = np.concatenate([tokens, np.repeat(tokens[:1], cfg.size - len(tokens), 0)])
        rows.append(tokens)
    info = dict(meta or {})
    info.update({
        "builder": "grbo.tokens.build k-disk", "config": asdict(cfg), "types": list(TYPE_NAMES),
        "num_samples": n_samples, "num_data_tokens": n_data, "num_fill_tokens": n_fill,
        "num_padding_tokens": [cfg.size - a - b for a, b in zip(n_data, n_fill)],
        "cluster_seconds": round(time.perf_counter() - t0, 3)})
    return MotionVocab.from_traj(torch.from_numpy(np.stack(rows)), info)
