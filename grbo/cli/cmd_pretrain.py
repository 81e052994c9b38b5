"""``grbo pretrain``: imitation (next-token prediction) pre-training with PyTorch Lightning."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = """Train a SMART-style policy by next-token prediction on logged (or synthetic) scenes.

examples:
  grbo pretrain --config configs/train/pretrain_nano.yaml
  grbo pretrain --config configs/train/pretrain_nano.yaml optim.lr=1e-4 model.preset=mini --out runs/m
  grbo pretrain --out runs/m --resume            (config from runs/m/config.yaml)
  grbo pretrain --config configs/train/pretrain_tiny.yaml trainer.devices=8 trainer.strategy=ddp

The run folder holds checkpoints/last.ckpt (resume point), csv/ and tensorboard/ logs, config.yaml
(the resolved config) and policy.pt (the grbo checkpoint for rollout/evaluate/posttrain)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("pretrain", help="imitation pre-training (next-token prediction)",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None,
                   help="YAML config (configs/train/*.yaml, configs/experiment/*.yaml); with --resume and "
                        "--out it defaults to OUT/config.yaml")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides, e.g. optim.lr=1e-4")
    p.add_argument("--out", default=None, help="run folder (overrides trainer.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.ckpt")
    p.add_argument("--resume-from", default=None, metavar="CKPT", help="continue from this Lightning checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--json", action="store_true", help="print a JSON summary at the end")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from grbo.errors import ConfigError
    from grbo.train.config import PretrainConfig, dump_config, load_config
    from grbo.train.loop import run_pretrain, with_out_dir

    path = args.config
    if path is None:
        if not (args.resume and args.out):
            raise ConfigError("--config is required (it may be left out only with --resume and --out)")
        path = Path(args.out) / "config.yaml"
    cfg = with_out_dir(load_config(PretrainConfig, path, args.overrides), args.out)
    if args.print_config:
        print(dump_config(cfg), end="")
        return 0
    res = run_pretrain(cfg, resume=args.resume_from or args.resume)
    summary = {"out_dir": str(res.out_dir), "policy": str(res.policy_path) if res.policy_path else None,
               "last_checkpoint": str(res.last_checkpoint), "global_step": res.global_step,
               "metrics": res.metrics}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        loss = res.metrics.get("train/loss")
        acc = res.metrics.get("train/acc")
        tail = f", loss {loss:.3f}, acc {acc:.3f}" if loss is not None and acc is not None else ""
        print(f"pretrain: {res.global_step} steps{tail}; policy -> {res.policy_path}")
    return 0
