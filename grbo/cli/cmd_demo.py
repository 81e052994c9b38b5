"""``grbo demo``: the whole story on a quick profile (about 15 minutes on 2 CPU cores)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="generate scenes, pre-train nano, post-train with GRBO, evaluate both, write a report",
        description="The quick profile of `grbo reproduce`: synthetic scenes, nano imitation pre-training, "
                    "GRBO post-training, WOSAC-protocol evaluation of both models, and a report "
                    "(tables.md, summary.json, training curves, a before/after rollout GIF). Resumable.")
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=2, help="evaluation processes over scenes (CPU)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from grbo.experiments.pipeline import Pipeline
    from grbo.experiments.profiles import get_profile

    t0 = time.time()
    out = Path(args.out)
    res = Pipeline(get_profile("demo"), out, device=args.device, workers=args.workers).run()
    print(Path(res["tables"]).read_text())
    print(f"demo finished in {(time.time() - t0) / 60:.1f} min. Files:")
    for f in [res["tables"], res["summary"], *res["figures"], *res["gifs"]]:
        print(f"  {f}")
    return 0
