"""Animations of a scene over its 91 steps: GIF (Pillow via imageio) or MP4 (imageio-ffmpeg).

``render_animation(scn, out, traj=None)`` draws the log, a rollout ([A, T, 3]) or several rollouts
side by side ([G, A, T, 3], one panel each with ``titles``). The map is drawn once per panel and
only agent artists change between frames.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from grbo.constants import DT, NUM_STEPS
from grbo.data.scenario import Scenario
from grbo.errors import GrboError
from grbo.fsutil import usual_permissions
from grbo.viz.render import SceneView


def _panels(traj: torch.Tensor | np.ndarray | None) -> list:
    if traj is None:
        return [None]
    if isinstance(traj, (list, tuple)):
        return list(traj)
    arr = traj.detach().cpu().numpy() if isinstance(traj, torch.Tensor) else np.asarray(traj)
    if arr.ndim == 3:
        return [arr]
    if arr.ndim == 4:
        return list(arr)
    raise ValueError(f"traj has shape {arr.shape}; expected [A, T, 3] or [G, A, T, 3]")


def animation_frames(
    scn: Scenario,
    traj: torch.Tensor | np.ndarray | None = None,
    *,
    titles: Sequence[str] | None = None,
    steps: Sequence[int] | None = None,
    panel_size: float = 5.0,
    dpi: int = 80,
    **view_kw,
) -> list[np.ndarray]:
    """RGB frames [H, W, 3] uint8, one per step (default all 91). ``traj`` None (log), [A, T, 3]
    or [G, A, T, 3] / a list of [A, T, 3] (G panels side by side; an entry None shows the log)."""
    panels = _panels(traj)
    if titles is not None and len(titles) != len(panels):
        raise ValueError(f"{len(titles)} titles for {len(panels)} panels")
    fig, axes = plt.subplots(
        1, len(panels), figsize=(panel_size * len(panels), panel_size), dpi=dpi, squeeze=False
    )
    views = [
        SceneView(ax, scn, tr, title=(titles[g] if titles else None), legend=(g == 0), **view_kw)
        for g, (ax, tr) in enumerate(zip(axes[0], panels))
    ]
    fig.tight_layout()
    # Blitting: render the static layer (map, axes, legend) once, then per frame only the agents.
    dynamic = [a for v in views for a in v.dynamic]
    for art in dynamic:
        art.set_visible(False)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    for art in dynamic:
        art.set_visible(True)
    frames = []
    for t in range(NUM_STEPS) if steps is None else steps:
        fig.canvas.restore_region(background)
        for v in views:
            for art in v.update(t):
                v.ax.draw_artist(art)
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return frames


def write_frames(frames: list[np.ndarray], out: str | os.PathLike, fps: float = 1.0 / DT) -> Path:
    """Write frames to ``out`` (.gif or .mp4), atomically (temporary file + rename)."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise GrboError(f"{out}: animation format {suffix!r} not supported (use .gif or .mp4)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=suffix)
    os.close(fd)
    try:
        if suffix == ".gif":
            _write_gif(tmp, frames, fps)
        else:
            import imageio.v2 as imageio

            h, w = frames[0].shape[:2]
            even = [f[: h - h % 2, : w - w % 2] for f in frames]  # yuv420p needs even sizes
            with imageio.get_writer(
                tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=1
            ) as wr:
                for f in even:
                    wr.append_data(f)
        usual_permissions(tmp)
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out


def _write_gif(path: str, frames: list[np.ndarray], fps: float) -> None:
    """GIF through Pillow with one fast octree palette per frame (much faster than median cut)."""
    from PIL import Image

    images = [Image.fromarray(f).quantize(colors=255, method=Image.Quantize.FASTOCTREE) for f in frames]
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(round(1000 / fps)),
        loop=0,
        optimize=False,
        disposal=1,
    )


def render_animation(
    scn: Scenario,
    out: str | os.PathLike,
    traj: torch.Tensor | np.ndarray | None = None,
    *,
    titles: Sequence[str] | None = None,
    fps: float = 1.0 / DT,
    **kw,
) -> Path:
    """Animate scene 0 over all 91 steps into ``out`` (.gif / .mp4). See ``animation_frames``."""
    return write_frames(animation_frames(scn, traj, titles=titles, **kw), out, fps=fps)


__all__ = ["animation_frames", "write_frames", "render_animation"]
