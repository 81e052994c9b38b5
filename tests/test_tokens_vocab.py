"""Motion vocabulary: file round trip, contour geometry, k-disk building, heading cleaning."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _tokens_helpers import make_scenario, random_tracks

from grbo.errors import ConfigError
from grbo.geometry import box_pose
from grbo.tokens.build import BuildConfig, build_vocab, deduplicate, kdisk, kinematic_windows
from grbo.tokens.match import clean_heading
from grbo.tokens.vocab import MotionVocab, token_type


@pytest.fixture(scope="module")
def small_vocab() -> MotionVocab:
    xy, heading = random_tracks(120, seed=0)
    return build_vocab([make_scenario(xy, heading)], BuildConfig(size=256, fill_pool=20_000))


def test_save_load_round_trip(small_vocab, tmp_path):
    path = small_vocab.save(tmp_path / "v.npz")
    loaded = MotionVocab.load(path)
    assert torch.equal(loaded.traj, small_vocab.traj)
    assert torch.equal(loaded.contour, small_vocab.contour)
    assert torch.equal(loaded.box, small_vocab.box)
    assert loaded.meta["num_data_tokens"] == small_vocab.meta["num_data_tokens"]
    assert loaded.size == 256 and tuple(loaded.contour.shape) == (3, 256, 6, 4, 2)


def test_bad_files_raise_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        MotionVocab.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="junk.npz"):
        MotionVocab.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "bad.npz", traj=np.zeros((3, 8, 5, 3), np.float32), box=np.ones((3, 2), np.float32),
             meta=np.array("{}"))
    with pytest.raises(ConfigError, match=r"expected \[3, K, 6, 3\]"):
        MotionVocab.load(tmp_path / "bad.npz")


def test_contour_is_the_canonical_box_along_the_trajectory(small_vocab):
    xy, heading = box_pose(small_vocab.contour)
    assert torch.allclose(xy, small_vocab.traj[..., :2], atol=1e-5)
    dh = torch.remainder(heading - small_vocab.traj[..., 2] + math.pi, 2 * math.pi) - math.pi
    assert dh.abs().max() < 1e-5
    side = (small_vocab.contour[..., 0, :] - small_vocab.contour[..., 1, :]).norm(dim=-1)  # widths
    assert torch.allclose(side[0], torch.full_like(side[0], 2.0), atol=1e-5)
    assert torch.allclose(side[1], torch.full_like(side[1], 1.0), atol=1e-5)


def test_token_type_maps_other_to_vehicle():
    assert token_type(torch.tensor([0, 1, 2, 3])).tolist() == [0, 1, 2, 0]


def test_build_starts_with_the_stationary_token_and_records_counts(small_vocab):
    assert torch.equal(small_vocab.traj[:, 0], torch.zeros(3, 6, 3))
    m = small_vocab.meta
    # all tracks are vehicles: pedestrians / cyclists get the stationary token + kinematic fill only
    assert m["num_data_tokens"][1] == m["num_data_tokens"][2] == 1
    assert m["num_data_tokens"][0] == 256 - 64  # the data fills all but the 1/4 kinematic reserve
    totals = zip(m["num_data_tokens"], m["num_fill_tokens"], m["num_padding_tokens"])
    assert [a + b + c for a, b, c in totals] == [256] * 3
    assert (small_vocab.traj[:, :, 0] == 0).all()


def test_kdisk_covers_every_sample_within_tolerance():
    rng = np.random.default_rng(0)
    samples = kinematic_windows(0, 5000, rng)
    tokens = kdisk(samples, 100_000, 0.2, (4.8, 2.0), rng)  # run until the pool is exhausted
    assert 10 < len(tokens) < 5000
    from grbo.tokens.build import _end_corners
    s, t = _end_corners(samples, 4.8, 2.0), _end_corners(tokens, 4.8, 2.0)
    d = np.linalg.norm(s[:, None] - t[None], axis=-1).mean(-1).min(1)  # nearest token per sample
    assert d.max() <= 2 * 0.2 + 1e-3
    assert np.median(d) < 0.2


def test_kdisk_fills_a_full_vocabulary_from_a_large_pool():
    # its speed is measured by benchmarks/bench_tokens.py
    rng = np.random.default_rng(1)
    samples = kinematic_windows(0, 200_000, rng)
    tokens = kdisk(samples, 2048, 0.05, (4.8, 2.0), rng)
    assert len(tokens) == 2048


def test_deduplicate_drops_exact_and_near_copies():
    a = np.zeros((4, 6, 3), np.float32)
    a[1, 1:, 0] = 0.001  # within the 0.01 grid of the stationary one
    a[2, 1:, 0] = np.arange(1, 6) * 0.5
    a[3] = a[2]
    out = deduplicate(a, 0.01)
    assert len(out) == 2


def test_heading_flip_cleaning():
    h = torch.tensor([0.0, 0.05, math.pi, math.pi, 0.1, 0.1, 3.0, 3.0])
    valid = torch.tensor([True, True, True, True, True, False, True, True])
    out = clean_heading(h, valid, 1.5)
    # flips at 2, 3 are held at the earlier heading; step 6 follows an invalid step, so it is kept
    assert torch.allclose(out, torch.tensor([0.0, 0.05, 0.05, 0.05, 0.1, 0.1, 3.0, 3.0]))
    assert torch.equal(clean_heading(h, valid, 4.0), h)
