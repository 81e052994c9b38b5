"""The ``grbo`` command line. Each subcommand lives in its own module ``grbo/cli/cmd_*.py`` that
defines ``register(subparsers)``; the parser sets ``func(args) -> int | None``."""

from __future__ import annotations

import argparse
import importlib
import sys

from grbo.errors import GrboError

# Order = order in ``grbo --help``. A module that is not installed yet is skipped.
COMMAND_MODULES = [
    "data", "render", "tokens", "pretrain", "rollout", "metrics", "evaluate", "export",
    "posttrain", "plot", "plan", "reproduce", "demo",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="grbo", description="Post-training and test-time scaling of tokenized traffic sim agents.")
    parser.add_argument("--version", action="version", version=f"grbo {__import__('grbo').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"grbo.cli.cmd_{name}")
        except ModuleNotFoundError as e:
            if e.name == f"grbo.cli.cmd_{name}":
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        rc = args.func(args)
    except GrboError as e:
        print(f"grbo {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"grbo {args.command}: error: file not found: {e.filename or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"grbo {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
