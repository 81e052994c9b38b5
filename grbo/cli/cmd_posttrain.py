"""``grbo posttrain --method grbo|catk|reinforce --init CKPT --config FILE [key=value ...]
[--resume] --out DIR``: RL / closed-loop post-training of a pre-trained policy.

``--init`` may be any policy checkpoint (a pre-trained one, or the ``final.ckpt`` of an earlier
post-training run: CAT-K then GRBO). The run directory gets ``config.yaml``, ``subset.txt``,
``metrics.csv``, ``tb/``, ``checkpoints/last.pt`` (for ``--resume``) and ``final.ckpt``.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("posttrain", help="post-train a policy with GRBO, CAT-K SFT or REINFORCE",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", choices=["grbo", "catk", "reinforce"],
                   help="post-training method (overrides the config's 'method')")
    p.add_argument("--init", required=True, help="checkpoint to start from (= the frozen KL reference)")
    p.add_argument("--config", help="YAML config (configs/train/posttrain_*.yaml); defaults = the paper's")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress lines")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. beta=0.05")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from grbo.train.config import load_config
    from grbo.train.posttrain import posttrain
    from grbo.train.posttrain_config import PosttrainConfig

    overrides = list(args.overrides)
    if args.method:
        overrides.append(f"method={args.method}")
    if not Path(args.init).is_file():
        raise FileNotFoundError(2, "no such checkpoint", args.init)
    cfg = load_config(PosttrainConfig, args.config, overrides)
    result = posttrain(cfg, args.init, args.out, resume=args.resume, progress=not args.quiet)
    print(f"posttrain: {cfg.method} finished; policy -> {result.checkpoint}; "
          f"curves: grbo plot {result.run_dir}")
    return 0
