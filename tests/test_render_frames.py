"""Rendering: still frames and animations of synthetic and real scenes, and the ``grbo render`` CLI."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from grbo.cli.main import main
from grbo.constants import CURRENT_INDEX, NUM_STEPS
from grbo.data.synth import generate_scene
from grbo.viz.render import BACKGROUND, KIND_COLOR, SDC_COLOR, agent_states, save_png
from grbo.viz.video import animation_frames, render_animation

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


@pytest.fixture(scope="module")
def scn():
    return generate_scene(21, control="signal")


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])


def _share_near(img: np.ndarray, hex_color: str, tol: int = 12) -> float:
    return float((np.abs(img[..., :3].astype(int) - _rgb(hex_color)).max(-1) <= tol).mean())


def test_png_has_map_agents_and_expected_colours(scn, tmp_path):
    out = tmp_path / "frame.png"
    save_png(scn, str(out), t=CURRENT_INDEX)
    img = imageio.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 500
    not_bg = 1.0 - _share_near(img, BACKGROUND, 3) - _share_near(img, "#ffffff", 3)
    assert not_bg > 0.05  # lanes, edges, lines and boxes cover a real part of the picture
    assert _share_near(img, SDC_COLOR) > 1e-4  # the SDC box (and red signals)
    assert _share_near(img, KIND_COLOR[0]) > 1e-3  # vehicles
    assert _share_near(img, "#f0b400", 20) > 1e-3  # yellow centre lines
    assert _share_near(img, "#000000", 40) > 5e-3  # road edges


def test_traj_replaces_the_log(scn):
    xy, head, valid = agent_states(scn)
    a = xy.shape[0]
    traj = np.concatenate([xy[:, 11:] + np.array([4.0, 0.0]), head[:, 11:, None]], -1)  # [A, 80, 3]
    xy2, _, valid2 = agent_states(scn, torch.as_tensor(traj, dtype=torch.float32))
    sim = valid[:, CURRENT_INDEX]
    assert np.allclose(xy2[sim, 20], xy[sim, 20] + [4.0, 0.0], atol=1e-3)
    assert np.allclose(xy2[:, :11], xy[:, :11])
    assert valid2[sim, 11:].all() and not valid2[~sim, 11:].any()
    log_frame = animation_frames(scn, steps=[60])[0]
    moved = animation_frames(scn, traj, steps=[60])[0]
    assert (np.abs(log_frame.astype(int) - moved.astype(int)).max(-1) > 30).mean() > 1e-3
    with pytest.raises(ValueError, match="traj has shape"):
        agent_states(scn, np.zeros((a + 1, 80, 3)))


def test_gif_has_91_frames(scn, tmp_path):
    out = render_animation(scn, tmp_path / "scene.gif", panel_size=3.0, dpi=50)
    frames = imageio.mimread(out)
    assert len(frames) == NUM_STEPS
    assert not np.array_equal(frames[0], frames[-1])  # agents move


def test_side_by_side_rollouts(scn):
    xy, head, _ = agent_states(scn)
    one = np.concatenate([xy, head[..., None]], -1)
    group = np.stack([one, one + np.array([0.0, 3.0, 0.0])])  # [G=2, A, 91, 3]
    single = animation_frames(scn, steps=[30], panel_size=3.0, dpi=50)[0]
    double = animation_frames(scn, group, titles=["log", "shifted"], steps=[30], panel_size=3.0, dpi=50)[0]
    assert double.shape[0] == single.shape[0] and double.shape[1] == 2 * single.shape[1]


def test_mp4_is_written(scn, tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    out = render_animation(scn, tmp_path / "scene.mp4", steps=range(0, NUM_STEPS, 10), panel_size=3.0, dpi=50)
    assert out.stat().st_size > 2000


def test_cli_renders_png_and_rejects_bad_suffix(scn, tmp_path, capsys):
    womd = pytest.importorskip("grbo.data.womd")
    src = tmp_path / "synth.tfrecord"
    womd.write_scenarios(src, [scn, generate_scene(22)])
    out = tmp_path / "cli.png"
    assert main(["render", str(src), "--out", str(out), "--scene", "1", "--time", "2.0"]) == 0
    assert out.stat().st_size > 10_000
    assert main(["render", str(src), "--out", str(tmp_path / "x.jpg")]) == 2
    assert main(["render", str(src), "--out", str(out), "--scene", "nope"]) == 2
    assert "no scene" in capsys.readouterr().err


def test_real_scene_renders(tmp_path):
    files = sorted(SHARED.glob("wod_*.tfrecord"))
    if not files:
        pytest.skip("shared WOMD scenes not available")
    womd = pytest.importorskip("grbo.data.womd")
    scn = next(iter(womd.read_scenarios(files[0])))
    out = tmp_path / "real.png"
    save_png(scn, str(out))
    img = imageio.imread(out)
    assert 1.0 - _share_near(img, BACKGROUND, 3) - _share_near(img, "#ffffff", 3) > 0.05
    assert _share_near(img, SDC_COLOR) > 1e-4


def test_animation_files_get_the_usual_permissions(tmp_path):
    import os

    from grbo.viz.video import write_frames

    frames = [np.full((8, 8, 3), v, dtype=np.uint8) for v in (0, 255)]
    umask = os.umask(0o022)
    os.umask(umask)
    out = write_frames(frames, tmp_path / "a.gif", fps=2.0)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]  # no temporary file left behind
