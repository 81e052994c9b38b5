"""Receding-horizon closed-loop planning of the SDC with Best-of-N (method.md, section 5).

Every token step (0.5 s) is a replanning step: 16 of them cover the 80 future steps (8 s).
At replanning step r the closed-loop time is ``c = 10 + 5 r`` (an index of the 91-step grid):

1. ``scene_at`` re-times the world so that index 10 is ``c``: history 0..10 = the executed
   states at ``c-10 .. c``; the future keeps the logged states (only the goal is read from it);
2. the candidate source (the shared rollout engine) draws ``n_warm`` Warm-K and ``n_topk``
   Top-K rollouts of 80 steps from that state; the Warm-K ones start near the previous plan;
3. each candidate is scored (``best_of_n.ego_score`` or ``global_score``) and the best kept;
4. only its first action (the first token = 5 steps) is executed for the ego; the other agents
   execute the first token of a candidate chosen without looking at scores (reactive sim agents
   driven by the policy) or replay the log (``others="log"``);
5. the chosen plan, shifted by one token, is the next step's warm start.
It stops after exactly 16 actions = 80 executed steps.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Literal, Protocol

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, DT, NUM_FUTURE_TOKENS, NUM_STEPS, STEPS_PER_TOKEN
from grbo.data.scenario import Scenario
from grbo.errors import ConfigError, DataError
from grbo.sampling.best_of_n import BestOfNConfig, adaptive_t_warm, choose_best, ego_score, global_score

Strategy = Literal["topk", "warmk", "hybrid"]
Others = Literal["policy", "log"]


@dataclass(frozen=True)
class WarmStart:
    """The previous plan, aligned to the new rollout: token step j targets the previous plan's
    pose at its token step j + 1. Only the ego (``agent``) has a target."""

    agent: int
    target: Tensor  # [16, 3] x, y, heading at token ends, scene frame
    target_valid: Tensor  # [16] bool
    t_warm: int  # token steps that follow the target


@dataclass(frozen=True)
class Candidates:
    """n candidate rollouts of one (re-timed) scene."""

    traj: Tensor  # [n, A, 80, 3] x, y, heading at the 80 steps after the current one
    pose: Tensor  # [n, A, 16, 3] at token ends
    valid: Tensor  # [n, A] bool: simulated agents


class CandidateSource(Protocol):
    """Draws n rollouts from a B = 1 scene: the first ``warm_rows`` are Warm-K rollouts towards
    ``warm`` (Top-K when ``warm`` is None), the rest Top-K."""

    def __call__(self, scn: Scenario, n: int, *, warm: WarmStart | None, warm_rows: int,
                 gen: torch.Generator) -> Candidates: ...


class StepCost(Protocol):
    """Per-step collision [n, A, T] bool and acceleration [n, A, T] m/s^2 of candidate rollouts,
    given the scene (for sizes) and the last two executed positions prev_xy [A, 2, 2]."""

    def __call__(self, scn: Scenario, cand: Candidates, prev_xy: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclass(frozen=True)
class PlannerConfig:
    """How the closed loop runs; ``split`` turns a strategy into the candidate-set sizes."""

    strategy: Strategy = "hybrid"
    bon: BestOfNConfig = dataclasses.field(default_factory=BestOfNConfig)
    others: Others = "policy"
    num_replans: int = NUM_FUTURE_TOKENS  # 16 replanning steps = 80 executed steps

    def __post_init__(self) -> None:
        if self.strategy not in ("topk", "warmk", "hybrid"):
            raise ConfigError(f"strategy={self.strategy!r}: choose topk, warmk or hybrid")
        if self.others not in ("policy", "log"):
            raise ConfigError(f"others={self.others!r}: choose policy or log")
        if not 1 <= self.num_replans <= NUM_FUTURE_TOKENS:
            raise ConfigError(f"num_replans={self.num_replans}: need 1..{NUM_FUTURE_TOKENS}")

    def split(self) -> tuple[int, int]:
        """(n_warm, n_topk): the same total for every strategy, so they cost the same."""
        total = self.bon.num_candidates
        return {"topk": (0, total), "warmk": (total, 0), "hybrid": (self.bon.n_warm, self.bon.n_topk)}[
            self.strategy]


@dataclass(frozen=True)
class PlanResult:
    """One closed-loop episode. World tensors are on the full 91-step grid."""

    xyz: Tensor  # [A, 91, 3] executed (history = log), scene frame
    heading: Tensor  # [A, 91]
    valid: Tensor  # [A, 91] bool
    ego: int
    plans: Tensor  # [R, 80, 3] the ego's chosen plan at each replanning step
    chosen: Tensor  # [R] int64 index of the chosen candidate (warm set first)
    chosen_warm: Tensor  # [R] bool: the chosen candidate was a Warm-K rollout
    t_warm: Tensor  # [R] int64 T_w used at each step
    actions: int  # first actions executed (= R)
    steps: int  # 10 Hz steps executed (= 5 R)
    replan_s: Tensor  # [R] float64 wall time of each replanning step, seconds


def scene_at(world: Scenario, c: int) -> Scenario:
    """Re-time a B = 1 world so that index 10 is absolute index ``c`` (10 <= c <= 90).

    ``world`` holds the executed states up to ``c`` and logged ones after; new index i is
    absolute index ``c - 10 + i``; indices past 90 become invalid (zeros). Signal states shift
    the same way; the map and everything else are unchanged.
    """
    if not CURRENT_INDEX <= c < NUM_STEPS:
        raise DataError(f"scene_at: c={c} outside {CURRENT_INDEX}..{NUM_STEPS - 1}")
    a = world.agents
    idx = torch.arange(NUM_STEPS, device=world.device) + (c - CURRENT_INDEX)
    inside = idx < NUM_STEPS
    take = idx.clamp(max=NUM_STEPS - 1)
    valid = a.valid[:, :, take] & inside

    def shift(t: Tensor) -> Tensor:
        out = t[:, :, take]
        keep = valid.view(*valid.shape, *([1] * (out.dim() - valid.dim())))
        return torch.where(keep, out, torch.zeros_like(out))

    agents = dataclasses.replace(a, xyz=shift(a.xyz), heading=shift(a.heading), velocity=shift(a.velocity),
                                 valid=valid)
    sig = world.signals  # signal states move with the clock too (the model reads index 10)
    signals = dataclasses.replace(sig, state=sig.state[:, :, take], valid=sig.valid[:, :, take] & inside)
    extras = {**world.extras, "time_offset": c - CURRENT_INDEX}
    return dataclasses.replace(world, agents=agents, signals=signals, extras=extras)


def _initial_world(scn: Scenario, others: Others) -> tuple[Scenario, int]:
    """The log, with agents that are not simulated removed in policy mode. -> (world, ego)."""
    if scn.num_scenes != 1:
        raise DataError(f"planner: one scene at a time, got B={scn.num_scenes}")
    ego = int(scn.sdc_index[0])
    if ego < 0 or not bool(scn.agents.valid[0, ego, CURRENT_INDEX]):
        raise DataError(f"scenario {scn.scenario_id[0]}: no SDC valid at the current step")
    a = scn.agents
    if others == "policy":
        keep = a.sim_mask[:, :, None]
        a = dataclasses.replace(a, valid=a.valid & keep)
    return dataclasses.replace(scn, agents=a), ego


def _execute(world: Scenario, c: int, xyh: Tensor, rows: Tensor) -> Scenario:
    """Write 5 executed steps c+1 .. c+5 for the agents in ``rows`` [A] bool. xyh [A, 5, 3]."""
    a = world.agents
    sl = slice(c + 1, c + 1 + STEPS_PER_TOKEN)
    m = rows[None, :, None]
    xyz = a.xyz.clone()
    z = a.xyz[:, :, c : c + 1, 2].expand(-1, -1, STEPS_PER_TOKEN)
    new = torch.cat([xyh[None, :, :, :2], z[..., None]], -1)
    xyz[:, :, sl] = torch.where(m[..., None], new, xyz[:, :, sl])
    heading = a.heading.clone()
    heading[:, :, sl] = torch.where(m, xyh[None, :, :, 2], heading[:, :, sl])
    prev = torch.cat([a.xyz[:, :, c : c + 1, :2], new[..., :2]], 2)
    vel = a.velocity.clone()
    vel[:, :, sl] = torch.where(m[..., None], torch.diff(prev, dim=2) / DT, vel[:, :, sl])
    valid = a.valid.clone()
    valid[:, :, sl] = torch.where(m, True, valid[:, :, sl])
    agents = dataclasses.replace(a, xyz=xyz, heading=heading, velocity=vel, valid=valid)
    return dataclasses.replace(world, agents=agents)


class ClosedLoopPlanner:
    """Drives the SDC of one scene by receding-horizon Best-of-N planning (module docstring)."""

    def __init__(self, source: CandidateSource, cost: StepCost, cfg: PlannerConfig = PlannerConfig()):
        self.source, self.cost, self.cfg = source, cost, cfg

    def run(self, scn: Scenario, seed: int = 0) -> PlanResult:
        """Plan one B = 1 scene for ``cfg.num_replans`` replanning steps with generator ``seed``."""
        cfg = self.cfg
        world, ego = _initial_world(scn, cfg.others)
        gen = torch.Generator(device=scn.device).manual_seed(seed)
        warm: WarmStart | None = None
        plans, chosen, chosen_warm, t_ws, times = [], [], [], [], []
        for r in range(cfg.num_replans):
            t0 = time.perf_counter()
            c = CURRENT_INDEX + STEPS_PER_TOKEN * r
            now = scene_at(world, c)
            cand, n_warm, t_w = self._propose(now, ego, warm, gen)
            prev_xy = world.agents.xy[0, :, c - 1 : c + 1]  # [A, 2, 2]
            best = choose_best(self._score(now, cand, prev_xy, ego))
            world = self._act(world, c, cand, best, ego, n_warm)
            pose = cand.pose[best, ego]
            target = torch.cat([pose[1:], pose[-1:]], 0)
            tv = torch.arange(NUM_FUTURE_TOKENS, device=pose.device) < NUM_FUTURE_TOKENS - 1
            warm = WarmStart(ego, target, tv, cfg.bon.t_warm)
            plans.append(cand.traj[best, ego])
            chosen.append(best)
            chosen_warm.append(best < n_warm)
            t_ws.append(t_w)
            times.append(time.perf_counter() - t0)
        a = world.agents
        return PlanResult(
            xyz=a.xyz[0], heading=a.heading[0], valid=a.valid[0], ego=ego, plans=torch.stack(plans),
            chosen=torch.tensor(chosen), chosen_warm=torch.tensor(chosen_warm), t_warm=torch.tensor(t_ws),
            actions=len(plans), steps=len(plans) * STEPS_PER_TOKEN,
            replan_s=torch.tensor(times, dtype=torch.float64))

    def _propose(self, now: Scenario, ego: int, warm: WarmStart | None,
                 gen: torch.Generator) -> tuple[Candidates, int, int]:
        """Warm set first, then the Top-K set. -> (candidates, n_warm, T_w used).

        With a fixed T_w both sets come from one call. The adaptive T_w needs the fresh Top-K
        samples first, so it draws them, picks T_w, then draws the Warm-K set.
        """
        n_warm, n_topk = self.cfg.split()
        bon = self.cfg.bon
        t_w = 0 if warm is None else bon.t_warm
        if not (bon.adaptive_t_warm and n_warm and n_topk and warm is not None):
            w = None if warm is None or t_w == 0 else dataclasses.replace(warm, t_warm=t_w)
            return self.source(now, n_warm + n_topk, warm=w, warm_rows=n_warm, gen=gen), n_warm, t_w
        topk = self.source(now, n_topk, warm=None, warm_rows=0, gen=gen)
        t_w = adaptive_t_warm(topk.pose[:, ego, :, :2], warm.target[:, :2], warm.target_valid, bon)
        w = None if t_w == 0 else dataclasses.replace(warm, t_warm=t_w)
        warm_set = self.source(now, n_warm, warm=w, warm_rows=n_warm, gen=gen)
        fields = ("traj", "pose", "valid")
        return Candidates(*(torch.cat([getattr(warm_set, f), getattr(topk, f)]) for f in fields)), n_warm, t_w

    def _score(self, now: Scenario, cand: Candidates, prev_xy: Tensor, ego: int) -> Tensor:
        collision, accel = self.cost(now, cand, prev_xy)  # [n, A, T] each
        bon = self.cfg.bon
        if bon.score == "ego":
            return ego_score(collision[:, ego], accel[:, ego], w_collision=bon.w_collision,
                             w_accel=bon.w_accel)
        valid = cand.valid[:, :, None].expand_as(collision)
        return global_score(collision, accel, valid, ego, w_collision=bon.w_collision, w_accel=bon.w_accel,
                            w_others=bon.w_others)

    def _act(self, world: Scenario, c: int, cand: Candidates, best: int, ego: int, n_warm: int) -> Scenario:
        """Execute the first token: the ego from the best candidate, the others (policy mode) from
        the first Top-K candidate (or candidate 0), which no score has looked at."""
        a_num = cand.traj.shape[1]
        is_ego = torch.arange(a_num, device=cand.traj.device) == ego
        world = _execute(world, c, cand.traj[best, :, :STEPS_PER_TOKEN], is_ego)
        if self.cfg.others == "policy":
            row = n_warm if n_warm < cand.traj.shape[0] else 0
            others = cand.valid[row] & ~is_ego
            world = _execute(world, c, cand.traj[row, :, :STEPS_PER_TOKEN], others)
        return world
