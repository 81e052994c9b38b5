"""``grbo reproduce``: the paper's tables at small scale (open loop) or the closed-loop study."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from grbo.errors import ConfigError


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
    p.add_argument("--jobs", type=int, default=1,
                   help="open-loop profiles: run the post-training chains (one per method and extra GRBO run) "
                        "in this many processes at once, threads and --workers split between them")
    p.add_argument("--beta-sweep", default=None, metavar="B1,B2,..",
                   help="open-loop profiles: extra GRBO runs at these KL weights (default: the profile's; "
                        "'' for none)")
    p.add_argument("--grbo-seeds", default=None, metavar="S1,S2,..",
                   help="open-loop profiles: extra GRBO runs with these training seeds (default: the "
                        "profile's; '' for none)")
    p.add_argument("--others", choices=("policy", "log"), default="policy",
                   help="closed-loop profile: the other agents are reactive sim agents driven by the policy "
                        "(default) or replay the log")
    p.add_argument("--goal-posttrain", choices=("grbo", "catk"), default=None,
                   help="closed-loop profile: post-train the goal model with this method on its training scenes "
                        "before planning (the small profile's RL settings, beta 0.1, 15%% subset)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.profile == "closed-loop":
        from grbo.experiments.closed_loop import reproduce_closed_loop

        out = Path(args.out or "results/closed_loop")
        res = reproduce_closed_loop(out, real_data=args.real_data, device=args.device, others=args.others,
                                    goal_posttrain=args.goal_posttrain)
        print((Path(res.get("out", out)) / "table.md").read_text())
        return 0
    from grbo.experiments.pipeline import Pipeline
    from grbo.experiments.profiles import get_profile

    prof = get_profile(args.profile)
    if args.beta_sweep is not None:
        prof = dataclasses.replace(prof, beta_sweep=_numbers(args.beta_sweep, float, "--beta-sweep"))
    if args.grbo_seeds is not None:
        prof = dataclasses.replace(prof, grbo_seeds=_numbers(args.grbo_seeds, int, "--grbo-seeds"))
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: need at least 1")
    out = Path(args.out or f"results/{prof.name}")
    res = Pipeline(prof, out, real_data=args.real_data, device=args.device, workers=args.workers).run(jobs=args.jobs)
    print(Path(res["tables"]).read_text())
    print(f"wrote {res['summary']}, {len(res['figures'])} figures, {len(res['gifs'])} GIFs under {out}")
    return 0


def _numbers(text: str, kind: Any, flag: str) -> tuple:
    """``"0.01,0.3"`` -> (0.01, 0.3); ``""`` -> ()."""
    try:
        return tuple(kind(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"{flag} {text!r}: expected a comma-separated list of numbers") from None
