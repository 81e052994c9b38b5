"""``grbo reproduce``: the paper's tables at small scale (open loop) or the closed-loop study."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce", help="reproduce the paper's tables at small scale (resumable per stage)",
        description="Profile 'small': generate synthetic scenes, pre-train nano, post-train CAT-K, "
                    "REINFORCE, GRBO and CAT-K+GRBO on 10%% of the training scenes, evaluate all five on "
                    "held-out scenes, their top-10%% safety-critical subset and (with --real-data) real "
                    "WOMD scenes; write tables.md, summary.json, curves and rollout GIFs. Profile "
                    "'closed-loop': Top-K vs hybrid Warm-K/Top-K receding-horizon planning. Re-running "
                    "the same command resumes from the last finished stage.")
    p.add_argument("--profile", default="small", help="small | demo | closed-loop")
    p.add_argument("--out", default=None, help="output folder (default results/<profile>)")
    p.add_argument("--real-data", default=None, help="real WOMD scenes to evaluate too (e.g. ../shared/data/womd)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=2, help="evaluation processes over scenes (CPU)")
    p.add_argument("--others", choices=("policy", "log"), default="policy",
                   help="closed-loop profile: the other agents are reactive sim agents driven by the policy "
                        "(default) or replay the log")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.profile == "closed-loop":
        from grbo.experiments.closed_loop import reproduce_closed_loop

        out = Path(args.out or "results/closed_loop")
        reproduce_closed_loop(out, real_data=args.real_data, device=args.device, others=args.others)
        print((out / "table.md").read_text())
        return 0
    from grbo.experiments.pipeline import Pipeline
    from grbo.experiments.profiles import get_profile

    prof = get_profile(args.profile)
    out = Path(args.out or f"results/{prof.name}")
    res = Pipeline(prof, out, real_data=args.real_data, device=args.device, workers=args.workers).run()
    print(Path(res["tables"]).read_text())
    print(f"wrote {res['summary']}, {len(res['figures'])} figures, {len(res['gifs'])} GIFs under {out}")
    return 0
