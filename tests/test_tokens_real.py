"""Tokenizer round trip on the 17 real WOMD scenes (issue 3 targets) and the ``grbo tokens`` CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from grbo.cli.main import main
from grbo.tokens.build import BuildConfig, build_vocab
from grbo.tokens.roundtrip import roundtrip
from grbo.tokens.vocab import MotionVocab

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


@pytest.fixture(scope="module")
def scenes():
    if not WOMD.is_dir():
        pytest.skip(f"{WOMD} not present")
    from grbo.data.womd import read_scenarios

    out = list(read_scenarios(sorted(WOMD.glob("*.tfrecord"))))
    assert len(out) == 17
    return out


def test_vocabulary_built_from_the_real_scenes_meets_the_target(scenes):
    vocab = build_vocab(scenes, BuildConfig())
    r = roundtrip(scenes, vocab)
    veh, ped, cyc = r["vehicle"], r["pedestrian"], r["cyclist"]
    assert veh["agents"] == 648 and ped["agents"] == 93 and cyc["agents"] == 3  # valid at index 10
    assert veh["tokens"] > 9000
    assert veh["end_pos_m"]["mean"] <= 0.03  # issue 3 (CAT-K's vocabulary: about 0.021 m)
    assert veh["end_pos_m"]["p95"] <= 0.06 and veh["hz_pos_m"]["mean"] <= 0.035
    assert veh["end_heading_rad"]["mean"] <= 0.01
    assert ped["end_pos_m"]["mean"] <= 0.04 and cyc["end_pos_m"]["mean"] <= 0.06


def test_shipped_synthetic_vocabulary_meets_the_target(scenes):
    vocab = MotionVocab.default()
    assert vocab.size == 2048 and "synth" in vocab.meta["sources"][0]
    r = roundtrip(scenes, vocab)
    assert r["vehicle"]["end_pos_m"]["mean"] <= 0.10  # issue 3 bound for a synthetic-only vocabulary
    assert r["vehicle"]["end_pos_m"]["mean"] <= 0.03  # what it measures (0.022 m) with some margin
    assert r["pedestrian"]["end_pos_m"]["mean"] <= 0.05 and r["cyclist"]["end_pos_m"]["mean"] <= 0.05
    assert r["vehicle"]["hz_pos_m"]["p95"] <= 0.12


def test_cli_build_and_roundtrip(scenes, tmp_path, capsys):
    files = [str(p) for p in sorted(WOMD.glob("wod_*.tfrecord"))]
    out = tmp_path / "v.npz"
    args = ["tokens", "build", "--data", *files, "--out", str(out), "--size", "512", "--tol", "0.05"]
    assert main(args) == 0
    vocab = MotionVocab.load(out)
    assert vocab.size == 512 and vocab.meta["num_scenes"] == 2
    capsys.readouterr()
    assert main(["tokens", "roundtrip", "--vocab", str(out), "--data", *files, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["num_scenes"] == 2 and result["vehicle"]["tokens"] > 500
    assert result["vehicle"]["end_pos_m"]["mean"] < 0.05
    assert main(["tokens", "roundtrip", "--vocab", str(tmp_path / "nope.npz"), "--data", *files]) == 2
