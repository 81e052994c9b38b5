"""``grbo tokens``: build a motion-token vocabulary, measure its round-trip error, show one.

    grbo tokens build --data PATH... --out VOCAB [--size K] [--tol M [M M]] [--seed S]
    grbo tokens build --synthetic 200 --out VOCAB          (scenes from grbo.data.synth)
    grbo tokens roundtrip --vocab VOCAB --data PATH... [--json] [--agents sim|all]
    grbo tokens info VOCAB
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING

from grbo.errors import ConfigError

if TYPE_CHECKING:
    from grbo.data.scenario import Scenario


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("tokens", help="motion-token vocabularies: build, roundtrip, info",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="tokens_command", metavar="ACTION")

    b = sub.add_parser("build", help="k-disk vocabulary from logged scenes")
    b.add_argument("--data", nargs="+", default=[], metavar="PATH", help="TFRecord files, globs or folders")
    b.add_argument("--synthetic", type=int, default=0, metavar="N", help="also use N synthetic scenes")
    b.add_argument("--synthetic-seed", type=int, default=0)
    b.add_argument("--out", required=True, metavar="VOCAB", help="output .npz")
    b.add_argument("--size", type=int, default=2048, help="tokens per type (default 2048)")
    b.add_argument("--tol", type=float, nargs="+", default=[0.05], metavar="M",
                   help="disk radius in metres (mean corner distance): one value, or one per type "
                        "(vehicle pedestrian cyclist)")
    b.add_argument("--seed", type=int, default=2)
    b.add_argument("--min-valid-steps", type=int, default=30)
    b.add_argument("--max-samples", type=int, default=204_800, help="per type")
    b.add_argument("--fill", choices=("kinematic", "repeat"), default="kinematic",
                   help="how to complete a type whose data runs out before --size tokens")
    b.add_argument("--reserve", type=float, default=None,
                   help="share of --size kept for kinematic tokens (default 0.25; 0 with --fill repeat)")
    b.set_defaults(func=_build)

    r = sub.add_parser("roundtrip", help="tokenize + detokenize logged scenes and report the error")
    r.add_argument("--vocab", default=None, help="vocabulary .npz (default: the shipped one)")
    r.add_argument("--data", nargs="+", required=True, metavar="PATH")
    r.add_argument("--agents", choices=("sim", "all"), default="sim",
                   help="score agents valid at the current step (sim, default) or all agents")
    r.add_argument("--json", action="store_true", help="print JSON instead of a table")
    r.add_argument("--out", default=None, help="also write the JSON result to this file")
    r.set_defaults(func=_roundtrip)

    i = sub.add_parser("info", help="print a vocabulary's metadata")
    i.add_argument("vocab")
    i.set_defaults(func=_info)
    p.set_defaults(func=lambda args: p.print_help() or 1)


def _scenes(paths: list[str], synthetic: int = 0, synthetic_seed: int = 0) -> Iterator[Scenario]:
    if paths:
        from grbo.data.womd import read_scenarios

        yield from read_scenarios(paths)
    if synthetic > 0:
        from grbo.data.synth import generate

        yield from generate(synthetic, synthetic_seed)


def _build(args: argparse.Namespace) -> int:
    from grbo.tokens.build import BuildConfig, build_vocab

    if not args.data and args.synthetic <= 0:
        raise ConfigError("tokens build: give --data PATH... and/or --synthetic N")
    tol = tuple(args.tol) * 3 if len(args.tol) == 1 else tuple(args.tol)
    if len(tol) != 3:
        raise ConfigError(f"--tol takes 1 or 3 values, got {len(args.tol)}: {args.tol}")
    reserve = (0.0 if args.fill == "repeat" else 0.25) if args.reserve is None else args.reserve
    cfg = BuildConfig(size=args.size, tol=tol, seed=args.seed, min_valid_steps=args.min_valid_steps,
                      max_samples=args.max_samples, fill=args.fill, reserve=reserve)
    t0 = time.perf_counter()
    sources = list(args.data)
    if args.synthetic:
        sources.append(f"grbo.data.synth.generate({args.synthetic}, {args.synthetic_seed})")
    vocab = build_vocab(_scenes(args.data, args.synthetic, args.synthetic_seed), cfg, sources=sources)
    vocab.save(args.out)
    m = vocab.meta
    seconds = time.perf_counter() - t0
    print(f"wrote {args.out}: K={vocab.size} from {m['num_scenes']} scenes in {seconds:.1f} s")
    for t, name in enumerate(m["types"]):
        print(f"  {name}: {m['num_samples'][t]} samples -> {m['num_data_tokens'][t]} data tokens, "
              f"{m['num_fill_tokens'][t]} kinematic fill, {m['num_padding_tokens'][t]} padding")
    return 0


def _roundtrip(args: argparse.Namespace) -> int:
    from grbo.fsutil import atomic_write_json
    from grbo.tokens.roundtrip import format_table, roundtrip
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.default() if args.vocab is None else MotionVocab.load(args.vocab)
    result = roundtrip(_scenes(args.data), vocab, agents=args.agents)
    result["vocab"] = args.vocab or "default"
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{result['num_scenes']} scenes, vocabulary {result['vocab']} (K={vocab.size}), "
              f"agents={args.agents}")
        print(format_table(result))
    return 0


def _info(args: argparse.Namespace) -> int:
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.load(args.vocab)
    print(vocab.describe())
    print(json.dumps(vocab.meta, indent=2))
    return 0
