"""The shared post-training loop of GRBO, CAT-K SFT and REINFORCE.

One iteration: take the next ``effective_batch`` scenes of the deterministic subset (a seeded
permutation per epoch), and for each micro-batch of ``micro_batch`` scenes let the method
``collect`` rollouts from the shared engine with the policy as it is at the start of the
iteration (``pi_old``; no gradients), score them and prepare its targets. Then ``ppo_epochs``
times: accumulate the method's loss over all micro-batches (each weighted by its share of the
effective batch), check loss and gradients for NaN/inf, clip the global grad norm and take one
AdamW step. One CSV/TensorBoard row per optimiser step; an atomic checkpoint every
``ckpt_every`` iterations, from which ``resume=True`` continues with the same scenes, the same
random streams (each micro-batch's generator is seeded from (seed, iteration, micro-batch)) and
therefore the same logged sequence.

A method is a small class (``grbo.train.grbo.GRBOMethod``, ``catk_sft.CatkMethod``,
``reinforce.ReinforceMethod``) implementing ``collect`` and ``loss``; rollout, reward, scoring and
logging are shared (``grbo.train.rollout_batch``).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from grbo.errors import ConfigError, GrboError
from grbo.fsutil import atomic_torch_save
from grbo.hardware import resolve_device
from grbo.train.config import save_config, to_dict
from grbo.train.posttrain_config import PosttrainConfig
from grbo.train.posttrain_log import (
    MetricsLogger,
    check_subset,
    choose_subset,
    iteration_scenes,
    iterations_per_epoch,
    write_subset,
)


class NonFiniteError(GrboError):
    """Loss or gradients became NaN/inf; the message names the optimiser step and iteration."""


@dataclass(frozen=True)
class PosttrainResult:
    run_dir: Path
    checkpoint: Path  # the final policy (grbo.model.checkpoint format)
    last_row: dict[str, float]


def method_class(name: str) -> type:
    """The method class for ``--method``."""
    if name == "grbo":
        from grbo.train.grbo import GRBOMethod

        return GRBOMethod
    if name == "catk":
        from grbo.train.catk_sft import CatkMethod

        return CatkMethod
    if name == "reinforce":
        from grbo.train.reinforce import ReinforceMethod

        return ReinforceMethod
    raise ConfigError(f"method={name!r}: choose grbo, catk or reinforce")


def load_training_scenes(cfg: PosttrainConfig) -> list:
    """The training scenes of ``cfg.data`` as a list of B = 1 Scenarios (on the CPU)."""
    if cfg.data.synthetic is not None:
        from grbo.data.synth import generate

        return list(generate(cfg.data.synthetic.num_scenes, cfg.data.synthetic.seed))
    if not cfg.data.train:
        raise ConfigError("data.train is empty: give training scenes (data.train=PATH or data.synthetic)")
    from grbo.data.dataset import load_scenarios

    return list(load_scenarios(list(cfg.data.train)))


def freeze_modules(policy: torch.nn.Module, prefixes: tuple[str, ...]) -> int:
    """Set requires_grad=False on parameters whose name starts with a prefix; returns how many
    parameter tensors were frozen. An unknown prefix is a ConfigError naming the known modules."""
    names = [n for n, _ in policy.named_parameters()]
    for p in prefixes:
        if not any(n == p or n.startswith(p + ".") for n in names):
            tops = sorted({n.split(".")[0] for n in names})
            raise ConfigError(f"freeze: no parameter under {p!r} (top-level modules: {', '.join(tops)})")
    count = 0
    for n, param in policy.named_parameters():
        if any(n == p or n.startswith(p + ".") for p in prefixes):
            param.requires_grad_(False)
            count += 1
    return count


def _lr_lambda(cfg: PosttrainConfig, total_steps: int) -> Callable[[int], float]:
    def f(step: int) -> float:
        warm = min(1.0, (step + 1) / cfg.lr_warmup) if cfg.lr_warmup > 0 else 1.0
        if cfg.lr_schedule == "constant" or total_steps <= 1:
            return warm
        progress = min(step, total_steps - 1) / (total_steps - 1)
        return warm * (cfg.lr_final_ratio + (1 - cfg.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))
    return f


class _Run:
    """Everything one post-training run holds (kept small so tests can drive it)."""

    def __init__(self, cfg: PosttrainConfig, init: Any, run_dir: Path, scenes: list | None,
                 resume: bool) -> None:
        from grbo.sim.rollout import RolloutEngine

        self.cfg, self.run_dir = cfg, run_dir
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        if isinstance(init, (str, Path)):
            from grbo.model.checkpoint import load_policy

            self.policy, self.vocab, extra = load_policy(str(init), self.device)
            self.init_meta = {"path": str(init), "extra_keys": sorted(str(k) for k in (extra or {}))}
        else:  # an in-memory (policy, vocab) pair, e.g. from a test or a pipeline
            policy, vocab = init
            self.policy, self.vocab, self.init_meta = copy.deepcopy(policy).to(self.device), vocab, {}
        self.vocab = self.vocab.to(self.device)
        self.ref = copy.deepcopy(self.policy).eval().requires_grad_(False)
        scenes = load_training_scenes(cfg) if scenes is None else scenes
        ids = [s.scenario_id[0] for s in scenes]
        chosen = choose_subset(ids, cfg.data.subset, cfg.data.subset_seed)
        self.scenes = [_limit_agents(scenes[i], cfg.data.max_agents) for i in chosen]
        subset_ids = [ids[i] for i in chosen]
        self.method = method_class(cfg.method)(cfg, self.policy, self.ref, self.vocab,
                                                    RolloutEngine(precision=cfg.rollout_precision,
                                                                  record_context=True))
        prefixes = cfg.freeze if cfg.freeze is not None else self.method.default_freeze
        self.policy.requires_grad_(True)
        freeze_modules(self.policy, tuple(prefixes))
        self.params = [p for p in self.policy.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ipe = iterations_per_epoch(len(self.scenes), cfg.effective_batch)
        self.total_iterations = cfg.epochs * self.ipe
        if cfg.max_iterations:
            self.total_iterations = min(self.total_iterations, cfg.max_iterations)
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, _lr_lambda(cfg, self.total_iterations * cfg.ppo_epochs))
        self.iteration, self.step = 0, 0
        rows: list[dict[str, float]] = []
        state_path = run_dir / "checkpoints" / "last.pt"
        if resume and state_path.is_file():
            check_subset(run_dir / "subset.txt", subset_ids)
            rows = self._load_state(state_path)
        elif resume:
            print(f"posttrain: no checkpoint under {state_path.parent}, starting from the beginning")
        run_dir.mkdir(parents=True, exist_ok=True)
        if not rows:
            write_subset(run_dir / "subset.txt", subset_ids)
        save_config(cfg, run_dir / "config.yaml")
        self.logger = MetricsLogger(run_dir, rows)

    def _load_state(self, path: Path) -> list[dict[str, float]]:
        state = torch.load(path, map_location=self.device, weights_only=False)
        if state["config"] != to_dict(self.cfg):
            changed = sorted(k for k in state["config"] if state["config"][k] != to_dict(self.cfg).get(k))
            raise ConfigError(f"{path}: the run was started with a different config "
                              f"(changed: {', '.join(changed)})")
        self.policy.load_state_dict(state["policy"])
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.iteration, self.step = int(state["iteration"]), int(state["step"])
        print(f"posttrain: resumed {self.run_dir} at iteration {self.iteration} (optimiser step {self.step})")
        return list(state["rows"])

    def save_state(self) -> None:
        state = {"policy": self.policy.state_dict(), "optimizer": self.opt.state_dict(),
                 "scheduler": self.sched.state_dict(), "iteration": self.iteration, "step": self.step,
                 "rows": self.logger.rows, "config": to_dict(self.cfg)}
        atomic_torch_save(state, self.run_dir / "checkpoints" / "last.pt")

    def save_final(self) -> Path:
        from grbo.model.checkpoint import save_checkpoint

        extra = {"posttrain": {"method": self.cfg.method, "config": to_dict(self.cfg),
                               "iterations": self.iteration, "steps": self.step,
                               "init_meta": _plain(self.init_meta)}}
        path = self.run_dir / "final.ckpt"
        save_checkpoint(path, self.policy, self.vocab, extra)
        return path


def _plain(meta: Any) -> Any:
    """Drop non-serialisable parts of a checkpoint's meta (keep plain data)."""
    if isinstance(meta, dict):
        return {str(k): _plain(v) for k, v in meta.items() if not isinstance(v, torch.Tensor)}
    if isinstance(meta, (list, tuple)):
        return [_plain(v) for v in meta]
    return meta if isinstance(meta, (str, int, float, bool, type(None))) else str(meta)


def _limit_agents(scn: Any, max_agents: int) -> Any:
    """Keep at most ``max_agents`` simulated agents of a B = 1 scene, nearest to the SDC first."""
    if max_agents <= 0 or scn.agents.mask.shape[1] <= max_agents:
        return scn
    import dataclasses

    from grbo.constants import CURRENT_INDEX

    a = scn.agents
    xy = a.xy[0, :, CURRENT_INDEX]
    sdc = int(scn.sdc_index[0])
    centre = xy[sdc] if sdc >= 0 else xy[a.sim_mask[0]].mean(0)
    dist = torch.linalg.vector_norm(xy - centre, dim=-1)
    dist = torch.where(a.sim_mask[0], dist, torch.full_like(dist, float("inf")))
    keep = torch.argsort(dist)[:max_agents].sort().values
    agents = dataclasses.replace(a, **{f.name: getattr(a, f.name)[:, keep] for f in dataclasses.fields(a)})
    return dataclasses.replace(scn, agents=agents)


def _aggregate(parts: list[tuple[dict[str, float], float]]) -> dict[str, float]:
    """Combine per-micro-batch stats: keys ending in ``_max`` take the maximum, ``time/`` keys
    the sum, everything else the weighted mean of its finite values."""
    out: dict[str, float] = {}
    for key in dict.fromkeys(k for s, _ in parts for k in s):
        vals = [(s[key], w) for s, w in parts if key in s]
        if key.endswith("_max"):
            out[key] = max(v for v, _ in vals)
        elif key.startswith("time/"):
            out[key] = sum(v for v, _ in vals)
        else:
            finite = [(v, w) for v, w in vals if math.isfinite(v)]
            wsum = sum(w for _, w in finite)
            out[key] = sum(v * w for v, w in finite) / wsum if wsum > 0 else math.nan
    return out


def _generator(device: torch.device, seed: int, iteration: int, micro: int) -> torch.Generator:
    gen = torch.Generator(device=device)
    gen.manual_seed((seed * 1_000_003 + iteration * 10_007 + micro) % (2 ** 63))
    return gen


def run_iteration(run: _Run) -> list[dict[str, float]]:
    """One iteration (collect, then ``ppo_epochs`` optimiser steps); returns the logged rows."""
    from grbo.data.scenario import collate

    cfg, method = run.cfg, run.method
    torch.manual_seed((cfg.seed * 1_000_003 + run.iteration) % (2 ** 63))  # dropout etc.: resumable
    epoch, positions = iteration_scenes(run.iteration, len(run.scenes), cfg.effective_batch, cfg.seed)
    t0 = time.perf_counter()
    batches, rollout_parts = [], []
    for m, lo in enumerate(range(0, len(positions), cfg.micro_batch)):
        scn = collate([run.scenes[i] for i in positions[lo:lo + cfg.micro_batch]]).to(run.device)
        mb, stats, weight = method.collect(scn, _generator(run.device, cfg.seed, run.iteration, m))
        batches.append((mb, weight))
        rollout_parts.append((stats, stats.get("_agents", 1.0)))
    rollout_stats = _aggregate(rollout_parts)
    rollout_stats.pop("_agents", None)
    t_collect = time.perf_counter() - t0
    total_weight = sum(w for _, w in batches)
    rows = []
    for ppo_epoch in range(cfg.ppo_epochs):
        t1 = time.perf_counter()
        run.opt.zero_grad(set_to_none=True)
        loss_parts = []
        for m, (mb, weight) in enumerate(batches):
            if weight <= 0:
                continue
            loss, stats = method.loss(mb, ppo_epoch)
            if not torch.isfinite(loss):
                raise NonFiniteError(
                    f"optimiser step {run.step} (iteration {run.iteration}, micro-batch {m}): loss is "
                    f"{float(loss.detach())}; stopping. Last good state: "
                    f"{run.run_dir / 'checkpoints' / 'last.pt'}")
            (loss * (weight / total_weight)).backward()
            loss_parts.append(({"train/loss": float(loss.detach()), **stats}, weight))
        grad_norm = _clip_and_check(run)
        lr = run.opt.param_groups[0]["lr"]
        run.opt.step()
        run.sched.step()
        row = {"step": float(run.step), "iteration": float(run.iteration), "epoch": float(epoch),
               "ppo_epoch": float(ppo_epoch), **rollout_stats, **_aggregate(loss_parts),
               "train/grad_norm": grad_norm, "train/lr": lr,
               "time/collect_s": t_collect, "time/update_s": time.perf_counter() - t1}
        rows.append(row)
        run.step += 1
    return rows


def _clip_and_check(run: _Run) -> float:
    grads = [p.grad for p in run.params if p.grad is not None]
    if not grads:
        return 0.0
    max_norm = run.cfg.grad_clip if run.cfg.grad_clip > 0 else float("inf")
    norm = float(torch.nn.utils.clip_grad_norm_(run.params, max_norm))
    if not math.isfinite(norm):
        bad = [n for n, p in run.policy.named_parameters()
               if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
        raise NonFiniteError(
            f"optimiser step {run.step} (iteration {run.iteration}): gradient norm is {norm} "
            f"(non-finite gradients in {', '.join(bad[:5]) or 'unknown'}); stopping. "
            f"Last good state: {run.run_dir / 'checkpoints' / 'last.pt'}")
    return norm


def posttrain(cfg: PosttrainConfig, init: str | Path | tuple, out: str | Path, *, resume: bool = False,
              scenes: list | None = None,
              on_iteration: Callable[[int, list[dict[str, float]]], None] | None = None,
              progress: bool = True) -> PosttrainResult:
    """Post-train the policy of checkpoint ``init`` with ``cfg.method``; returns the run directory,
    the final checkpoint (loadable by ``grbo.model.checkpoint.load_policy``) and the last row.

    ``init`` is a checkpoint path (any policy checkpoint, e.g. a CAT-K run's ``final.ckpt``) or an
    in-memory ``(policy, vocab)`` pair (copied; the caller's module is not changed). The frozen
    KL reference is a copy of the initial policy.

    ``scenes`` (a list of B = 1 Scenarios) replaces ``cfg.data``; ``on_iteration(iteration, rows)``
    is called after each iteration (after its checkpoint), e.g. to stop a test run.
    """
    run_dir = Path(out)
    run = _Run(cfg, init, run_dir, scenes, resume)
    last: dict[str, float] = run.logger.rows[-1] if run.logger.rows else {}
    try:
        while run.iteration < run.total_iterations:
            rows = run_iteration(run)
            run.iteration += 1
            for row in rows:
                if (run.iteration - 1) % cfg.log_every == 0 or run.iteration == run.total_iterations:
                    run.logger.log(row)
            last = rows[-1]
            if run.iteration % cfg.ckpt_every == 0 or run.iteration == run.total_iterations:
                run.save_state()
            if progress:
                print(_progress_line(run, last), flush=True)
            if on_iteration is not None:
                on_iteration(run.iteration, rows)
        ckpt = run.save_final()
    finally:
        run.logger.close()
    return PosttrainResult(run_dir=run_dir, checkpoint=ckpt, last_row=last)


def _progress_line(run: _Run, row: dict[str, float]) -> str:
    keys = [("rollout/collision_rate", "coll"), ("rollout/reward_mean", "R"), ("train/kl", "kl"),
            ("train/clip_frac", "clip"), ("train/entropy_norm", "H"), ("train/loss", "loss")]
    parts = [f"{short}={row[k]:.4f}" for k, short in keys if k in row and math.isfinite(row[k])]
    secs = row.get("time/collect_s", 0.0) + row.get("time/update_s", 0.0)
    return (f"[{run.cfg.method}] iteration {run.iteration}/{run.total_iterations} (step {run.step}, "
            f"{secs:.1f} s) " + " ".join(parts))
