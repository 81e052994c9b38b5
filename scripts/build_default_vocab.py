"""Build the vocabulary shipped as ``grbo/tokens/default_vocab.npz`` from synthetic scenes only.

    .venv/bin/python scripts/build_default_vocab.py [--scenes 300] [--seed 0] [--out FILE]

The scenes come from ``grbo.data.synth.generate(scenes, seed)``; clustering uses the default
``BuildConfig`` (2048 tokens per type, tol 0.05 m, 1/4 kinematic reserve, seed 2). No real data is
read, so the file may ship with the package.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from grbo.data.synth import generate
from grbo.tokens.build import BuildConfig, build_vocab
from grbo.tokens.vocab import DEFAULT_VOCAB_PATH


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_VOCAB_PATH)
    args = parser.parse_args()
    t0 = time.perf_counter()
    vocab = build_vocab(generate(args.scenes, args.seed), BuildConfig(),
                        sources=[f"grbo.data.synth.generate({args.scenes}, {args.seed})"])
    vocab.save(args.out)
    os.chmod(args.out, 0o644)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")
    print(vocab.describe())


if __name__ == "__main__":
    main()
