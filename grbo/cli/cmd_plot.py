"""``grbo plot RUN_DIR... --out DIR``: training-curve PNGs of post-training runs and, for several
runs, the beta trade-off plot (collision vs realism)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="draw training curves (and a beta sweep) of post-training runs",
                       description=__doc__)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="post-training run folders (metrics.csv)")
    p.add_argument("--out", required=True, help="directory for the PNG files")
    p.add_argument("--smooth", type=int, default=1, help="moving-average window in logged steps (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from grbo.viz.curves import plot_runs

    written = plot_runs(args.runs, args.out, smooth=args.smooth)
    for path in written:
        print(path)
    return 0
