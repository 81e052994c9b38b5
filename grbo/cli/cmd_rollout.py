"""``grbo rollout``: closed-loop WOSAC-shaped rollouts of a trained policy.

    grbo rollout --checkpoint CKPT --data PATH... --rollouts 32 --out FILE_OR_DIR
                 [--sampler top_k --k 48 --temperature 1.0 --p 0.9 --seed S --device cpu]

Output: one .npz per scene. With one scene and --out ending in .npz, that file; otherwise --out
is a folder holding <scenario_id>.npz. Each file holds:

  x, y, z, heading  float32 [R, A, 80]  R rollouts, A agents, steps 11 .. 90 (8 s at 10 Hz),
                                        scene frame (metres, radians); z is the logged z at
                                        step 10, held constant (the model does not predict z)
  object_id         int64   [A]         WOMD track id of each agent: every agent valid at step 10
  is_sdc            bool    [A]
  scenario_id       str     []
  sampler           str     []          sampler name and options, e.g. "top_k k=48 temperature=1.0"

All rollouts of a scene draw from one torch.Generator seeded with S (same S -> same file).
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import numpy as np
import torch

from grbo.cli.options import add_edge_table
from grbo.constants import CURRENT_INDEX, WOSAC_ROLLOUTS
from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_bytes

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
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                   help="network compute precision (bf16: faster on AMX CPUs and GPUs)")
    add_edge_table(p, "rollouts")
    p.add_argument("--limit", type=int, default=0, help="stop after N scenes (0: all)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from grbo.data.womd import read_scenarios
    from grbo.model.checkpoint import load_policy
    from grbo.sim.rollout import RolloutEngine

    if args.rollouts < 1:
        raise ConfigError(f"--rollouts={args.rollouts}: must be >= 1")
    policy, _, _ = load_policy(args.checkpoint, args.device)
    options = {name: getattr(args, name) for name in _SAMPLER_OPTIONS[args.sampler]}
    label = " ".join([args.sampler] + [f"{k}={v}" for k, v in options.items()])
    out = Path(args.out)
    engine = RolloutEngine(precision=args.precision, edge_table_size=args.edge_table)
    scenes = read_scenarios(args.data)
    written: list[Path] = []
    start = time.perf_counter()
    for i, scn in enumerate(scenes):
        if args.limit and i >= args.limit:
            break
        if i == 1 and out.suffix == ".npz":
            raise ConfigError(f"--out {out} names one file but --data holds several scenes; give a folder")
        gen = torch.Generator(device=args.device).manual_seed(args.seed)
        ro = engine.rollout(policy, scn, args.sampler, args.rollouts, gen=gen, **options)
        path = out if out.suffix == ".npz" else out / f"{scn.scenario_id[0]}.npz"
        written.append(write_rollout_npz(path, scn, ro.traj, label))
        print(f"rollout: {scn.scenario_id[0]}: {int(scn.agents.sim_mask.sum())} agents x {args.rollouts} "
              f"rollouts -> {path} ({time.perf_counter() - start:.1f} s)")
    if not written:
        raise ConfigError(f"--data {' '.join(args.data)} holds no scenes")
    return 0


def write_rollout_npz(path: Path, scn, traj: torch.Tensor, sampler: str = "") -> Path:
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
