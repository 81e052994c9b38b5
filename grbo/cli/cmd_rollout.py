"""``grbo rollout``: closed-loop WOSAC-shaped rollouts of a trained policy.

    grbo rollout --checkpoint CKPT --data PATH... --rollouts 32 --out FILE_OR_DIR
                 [--sampler top_k --k 48 --temperature 1.0 --p 0.9 --seed S --device cpu]
                 [--workers N]

Output: one .npz per scene. With one scene and --out ending in .npz, that file; otherwise --out
is a folder holding <scenario_id>.npz. Each file holds:

  x, y, z, heading  float32 [R, A, 80]  R rollouts, A agents, steps 11 .. 90 (8 s at 10 Hz),
                                        scene frame (metres, radians); z is the logged z at
                                        step 10, held constant (the model does not predict z)
  object_id         int64   [A]         WOMD track id of each agent: every agent valid at step 10
  is_sdc            bool    [A]
  scenario_id       str     []
  sampler           str     []          sampler name and options, e.g. "top_k k=48 temperature=1.0"

All rollouts of a scene draw from one torch.Generator seeded with S (same S -> same file, whatever
the number of --workers: N processes over the scenes, one thread each, for throughput on CPUs,
where one process with N threads scales poorly on these small operations).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import itertools
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from grbo.cli.options import add_edge_table
from grbo.constants import CURRENT_INDEX, WOSAC_ROLLOUTS
from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_bytes

if TYPE_CHECKING:
    from torch import Tensor

_SAMPLER_OPTIONS = {"argmax": (), "temperature": ("temperature",), "top_k": ("k", "temperature"),
                    "top_p": ("p", "temperature")}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("rollout", help="WOSAC-shaped closed-loop rollouts of a policy checkpoint",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="policy checkpoint (.pt)")
    p.add_argument("--data", required=True, nargs="+", metavar="PATH",
                   help="Scenario TFRecords, globs or folders")
    p.add_argument("--rollouts", type=int, default=WOSAC_ROLLOUTS, help="rollouts per scene (default 32)")
    p.add_argument("--out", required=True, metavar="FILE_OR_DIR")
    p.add_argument("--sampler", default="top_k", choices=sorted(_SAMPLER_OPTIONS))
    p.add_argument("--k", type=int, default=48, help="top_k: candidates (CAT-K WOSAC setting 48)")
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--p", type=float, default=0.9, help="top_p: nucleus mass")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                   help="network compute precision (bf16: faster on AMX CPUs and GPUs)")
    add_edge_table(p, "rollouts")
    p.add_argument("--limit", type=int, default=0, help="stop after N scenes (0: all)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes over the scenes, one thread each (CPU; same files as 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.rollouts < 1:
        raise ConfigError(f"--rollouts={args.rollouts}: must be >= 1")
    if args.workers < 1:
        raise ConfigError(f"--workers={args.workers}: must be >= 1")
    if args.workers > 1 and args.device not in ("cpu", "auto"):
        raise ConfigError(f"--workers={args.workers} is for the CPU; on {args.device} use one process")
    options = {name: getattr(args, name) for name in _SAMPLER_OPTIONS[args.sampler]}
    job = RolloutJob(checkpoint=str(args.checkpoint), device="cpu" if args.workers > 1 else args.device,
                     precision=args.precision, edge_table=args.edge_table, sampler=args.sampler, options=options,
                     rollouts=args.rollouts, seed=args.seed,
                     label=" ".join([args.sampler] + [f"{k}={v}" for k, v in options.items()]))
    out = Path(args.out)
    if args.workers == 1:
        written = _run_here(job, args, out)
    else:
        written = _run_workers(job, args, out)
    if not written:
        raise ConfigError(f"--data {' '.join(args.data)} holds no scenes")
    return 0


def _run_here(job: RolloutJob, args: argparse.Namespace, out: Path) -> int:
    from grbo.data.womd import read_scenarios
    from grbo.hardware import resolve_device

    job.device = str(resolve_device(job.device))
    scenes = _limited(read_scenarios(args.data), args.limit, out)
    start = time.perf_counter()
    job.load()
    return _report((job.run_scene(scn, _scene_path(out, scn)) for scn in scenes), args.rollouts, start)


def _run_workers(job: RolloutJob, args: argparse.Namespace, out: Path) -> int:
    """``args.workers`` single-thread processes over the scenes. The pool starts before this process
    imports torch, so that the workers' start-up (mostly importing torch, ~3.5 s on a 2 GHz core)
    overlaps this process's own."""
    import multiprocessing as mp

    start = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers, initializer=_init_worker, initargs=(job,)) as pool:
        import torch

        from grbo.data.womd import read_scenarios
        from grbo.model.checkpoint import load_policy

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # this process only reads scenes; its spinning threads would slow the workers
        try:
            load_policy(job.checkpoint, "cpu")  # a bad checkpoint fails here with one message (the pool stops)
            scenes = _limited(read_scenarios(args.data), args.limit, out)
            jobs = ((scn.to("cpu").to_numpy(), str(_scene_path(out, scn)))
                    for scn in largest_first(scenes, LOOKAHEAD_PER_WORKER * args.workers))
            written = _report(pool.imap(_worker_scene, jobs), args.rollouts, start)
            pool.close()
            pool.join()
        finally:
            torch.set_num_threads(threads)
    return written


@dataclasses.dataclass
class RolloutJob:
    """What ``grbo rollout`` does to each scene (picklable: sent to worker processes)."""

    checkpoint: str
    device: str
    precision: str
    edge_table: int
    sampler: str
    options: dict
    rollouts: int
    seed: int
    label: str
    policy: object = None
    engine: object = None

    def load(self) -> None:
        from grbo.model.checkpoint import load_policy
        from grbo.sim.rollout import RolloutEngine

        self.policy = load_policy(self.checkpoint, self.device)[0]
        self.engine = RolloutEngine(precision=self.precision, edge_table_size=self.edge_table, scores=False)

    def run_scene(self, scn, path: Path) -> tuple[str, int, Path]:
        """Roll out one scene and write its file -> (scenario id, simulated agents, path)."""
        import torch

        gen = torch.Generator(device=self.device).manual_seed(self.seed)
        ro = self.engine.rollout(self.policy, scn, self.sampler, self.rollouts, gen=gen, **self.options)
        return scn.scenario_id[0], int(scn.agents.sim_mask.sum()), write_rollout_npz(path, scn, ro.traj, self.label)


_WORKER: dict = {}  # "job": this worker's RolloutJob, "error": why it failed to load


def _init_worker(job: RolloutJob) -> None:
    import torch

    torch.set_num_threads(1)
    try:
        job.load()
    except Exception as e:  # noqa: BLE001  (the parent reports a bad checkpoint in one line; a task re-raises)
        _WORKER["error"] = e
    _WORKER["job"] = job


def _worker_scene(item: tuple[dict, str]) -> tuple[str, int, Path]:
    from grbo.data.scenario import Scenario

    if "error" in _WORKER:
        raise _WORKER["error"]
    arrays, path = item
    return _WORKER["job"].run_scene(Scenario.from_numpy(arrays), Path(path))


LOOKAHEAD_PER_WORKER = 16  # scenes read ahead per worker process to hand out the largest first


def largest_first(scenes, window: int):
    """The scenes in windows of ``window``, each window's largest (most simulated agents) first, so
    that the last scenes handed to the workers are small ones and no worker finishes long after the
    others (a stream of scenes stays a stream: at most ``window`` are held)."""
    it = iter(scenes)
    while buf := list(itertools.islice(it, window)):
        yield from sorted(buf, key=lambda s: -int(s.agents.sim_mask.sum()))


def _limited(scenes, limit: int, out: Path):
    """The first ``limit`` scenes (0: all); a one-file --out takes one scene only."""
    for i, scn in enumerate(scenes):
        if limit and i >= limit:
            return
        if i == 1 and out.suffix == ".npz":
            raise ConfigError(f"--out {out} names one file but --data holds several scenes; give a folder")
        yield scn


def _scene_path(out: Path, scn) -> Path:
    return out if out.suffix == ".npz" else out / f"{scn.scenario_id[0]}.npz"


def _report(results, rollouts: int, start: float) -> int:
    n = 0
    for scenario_id, agents, path in results:
        n += 1
        print(f"rollout: {scenario_id}: {agents} agents x {rollouts} rollouts -> {path} "
              f"({time.perf_counter() - start:.1f} s)", flush=True)
    return n


def write_rollout_npz(path: Path, scn, traj: Tensor, sampler: str = "") -> Path:
    """Write the rollouts of one scene: traj [R, A, 80, 3] scene-frame poses of all A agents of
    ``scn`` (B = 1); keeps the agents valid at step 10 (see the module docstring for the layout)."""
    keep = scn.agents.sim_mask[0]
    t = traj[:, keep].detach().cpu().float()
    z = scn.agents.xyz[0, keep, CURRENT_INDEX, 2].cpu().float()
    arrays = {
        "x": t[..., 0].numpy(), "y": t[..., 1].numpy(),
        "z": z[None, :, None].expand(t.shape[0], -1, t.shape[2]).contiguous().numpy(),
        "heading": t[..., 2].numpy(),
        "object_id": scn.agents.object_id[0, keep].cpu().numpy().astype(np.int64),
        "is_sdc": scn.agents.is_sdc[0, keep].cpu().numpy(),
        "scenario_id": np.array(scn.scenario_id[0]), "sampler": np.array(sampler),
    }
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())
