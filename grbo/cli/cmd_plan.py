"""``grbo plan``: closed-loop receding-horizon planning of the SDC with Best-of-N test-time
scaling (Top-K, Warm-K, hybrid), on unprotected straight / right-turn intersection scenes."""

from __future__ import annotations

import argparse
import json

from grbo.cli.options import add_edge_table
from grbo.errors import ConfigError

HELP = """Drive the SDC by replanning every 0.5 s (16 replanning steps, 8 s): draw candidate rollouts
with the policy, score them with S = -1/T sum_t (w_c Colli_t + w_a |Accel_t|), execute the first
token of the best, keep it as the next warm start. The other agents are reactive sim agents
driven by the policy (--others policy) or replay the log (--others log).

examples:
  grbo plan --checkpoint runs/goal/policy.pt --data scenes/ --strategy topk,hybrid --out out/plan
  grbo plan --checkpoint runs/goal/policy.pt --synthetic 4 --strategy topk,hybrid,hybrid+adaptive \\
      --out out/plan
  grbo plan --checkpoint CKPT --data scenes/ --scenes out/plan/scenes.json --seeds 0,1,2 --out out/plan2

Strategies (comma-separated): topk, warmk, hybrid; options '+global' (multi-agent score) and
'+adaptive' (T_w per step from plan agreement, hybrid only). Every strategy draws
n_warm + n_topk candidates per step; hybrid splits them. Writes OUT/summary.json, table.md,
per_scene.json/.csv, scenes.json and gifs/<scene>.gif (the first two strategies side by side)."""


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers, e.g. 0,1,2") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plan", help="closed-loop planning with Warm-K / Best-of-N test-time scaling",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="policy checkpoint (ideally goal-conditioned)")
    p.add_argument("--data", nargs="+", default=None, help="Scenario TFRecords (files, globs, folders)")
    p.add_argument("--synthetic", type=int, default=0, metavar="N",
                   help="also plan N generated unprotected scenes per type (straight, right turn)")
    p.add_argument("--synthetic-seed", type=int, default=0)
    p.add_argument("--scenes", default=None, metavar="LIST", help="scene list JSON {type: [ids]} to plan")
    p.add_argument("--max-scenes", type=int, default=None, metavar="N", help="at most N scenes per type")
    p.add_argument("--strategy", default="topk,hybrid",
                   help="comma-separated strategies (default topk,hybrid)")
    p.add_argument("--n-warm", type=int, default=8, help="Warm-K candidates per step (hybrid)")
    p.add_argument("--n-topk", type=int, default=8, help="Top-K candidates per step (hybrid)")
    p.add_argument("--k", type=int, default=8, help="top-K of both samplers")
    p.add_argument("--t-warm", type=int, default=2, help="T_w: token steps that follow the previous plan")
    p.add_argument("--w-collision", type=float, default=20.0, help="w_c of the score")
    p.add_argument("--w-accel", type=float, default=1.0, help="w_a of the score (per m/s^2)")
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--others", choices=("policy", "log"), default="policy")
    p.add_argument("--crop", type=float, default=None, metavar="M",
                   help="simulate only agents that come within M metres of the logged SDC (CPU budget)")
    add_edge_table(p, "candidate rollouts")
    p.add_argument("--seeds", type=_ints, default=(0, 1, 2), help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--gif", type=int, default=2, metavar="N", help="side-by-side GIFs of the first N scenes")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from grbo.plan.study import StudyConfig, markdown_table, run_closed_loop_study
    from grbo.sampling.best_of_n import BestOfNConfig

    if not args.data and not args.synthetic:
        raise ConfigError("plan: give --data PATH and/or --synthetic N")
    bon = BestOfNConfig(n_warm=args.n_warm, n_topk=args.n_topk, k=args.k, t_warm=args.t_warm,
                        w_collision=args.w_collision, w_accel=args.w_accel)
    strategies = tuple(s.strip() for s in args.strategy.split(",") if s.strip())
    cfg = StudyConfig(strategies=strategies, seeds=args.seeds, bon=bon, others=args.others,
                      temperature=args.temperature, crop_radius=args.crop, gif_scenes=args.gif,
                      edge_table_size=args.edge_table)
    summary = run_closed_loop_study(args.checkpoint, data=args.data, scene_list=args.scenes,
                                    synthetic=args.synthetic, synthetic_seed=args.synthetic_seed,
                                    max_per_type=args.max_scenes, out_dir=args.out, cfg=cfg,
                                    device=args.device)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(markdown_table(summary["rows"]), end="")
        print(f"plan: results in {args.out} (summary.json, table.md, per_scene.csv, gifs/)")
    return 0
