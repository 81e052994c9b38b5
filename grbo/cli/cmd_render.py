"""``grbo render``: draw a scene as a PNG, or animate its 9.1 s as a GIF / MP4.

    grbo render PATH --out FILE.png|.gif|.mp4 [--scene ID] [--time T | --step N] [--radius M]

PATH is anything ``grbo.data.womd.read_scenarios`` accepts (file, glob, folder). ``--scene``
picks a scene by its scenario id or by its position in PATH (0-based; default: the first).
``--time`` is seconds relative to the current step (-1.0 .. 8.0; default 0 = step 10), used for
PNG output; ``--step`` gives the 10 Hz step index (0 .. 90) instead.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from grbo.constants import CURRENT_INDEX, DT, NUM_STEPS
from grbo.errors import GrboError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "render",
        help="draw a scene (PNG) or animate it (GIF / MP4)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", metavar="PATH", help="Scenario TFRecord file, glob or folder")
    p.add_argument("--out", required=True, metavar="FILE", help="output .png, .gif or .mp4")
    p.add_argument("--scene", default=None, metavar="ID", help="scenario id or 0-based index in PATH")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--time", type=float, default=None, metavar="T", help="seconds from the current step")
    g.add_argument("--step", type=int, default=None, metavar="N", help="step index 0..90")
    p.add_argument("--radius", type=float, default=60.0, metavar="M", help="half width of the view (m)")
    p.add_argument("--fps", type=float, default=1.0 / DT, help="animation frames per second")
    p.set_defaults(func=run)


def pick_scene(path: str, scene: str | None):
    """The scene of ``path`` named by id or index (first if None); GrboError if absent."""
    from grbo.data.womd import read_scenarios

    index = int(scene) if scene is not None and scene.isdigit() else None
    seen = 0
    for i, scn in enumerate(read_scenarios(path)):
        seen += 1
        if scene is None or scn.scenario_id[0] == scene or index == i:
            return scn
    if seen == 0:
        raise GrboError(f"{path}: no scenes found")
    raise GrboError(f"{path}: no scene with id or index {scene!r} among {seen} scenes")


def step_of(time: float | None, step: int | None) -> int:
    t = CURRENT_INDEX if step is None else step
    if time is not None:
        t = CURRENT_INDEX + int(round(time / DT))
    if not 0 <= t < NUM_STEPS:
        raise GrboError(
            f"--time/--step selects step {t}; it must lie in 0..{NUM_STEPS - 1} (time -1.0 .. 8.0 s)"
        )
    return t


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise GrboError(f"--out {out}: unsupported format {suffix!r} (use .png, .gif or .mp4)")
    t = step_of(args.time, args.step)
    scn = pick_scene(args.path, args.scene)
    if suffix == ".png":
        from grbo.viz.render import save_png

        save_png(scn, str(out), t=t, radius=args.radius)
    else:
        from grbo.viz.video import render_animation

        render_animation(
            scn, out, fps=args.fps, radius=args.radius, titles=[f"scenario {scn.scenario_id[0]}"]
        )
    print(f"wrote {out}")
    return 0
