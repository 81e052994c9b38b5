"""Checkpoints and the ``grbo rollout`` command: round trip, mismatches, npz layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_fixtures import shared_dir, synthetic_inputs, tiny_vocab

from grbo.errors import ConfigError
from grbo.model.checkpoint import load_policy, save_checkpoint
from grbo.model.config import ModelConfig
from grbo.model.policy import SmartPolicy
from grbo.tokens.vocab import MotionVocab


def _vocab(k=32, seed=0):
    v = tiny_vocab(k, seed)
    return MotionVocab.from_traj(v.traj, {"test": True})


def test_checkpoint_round_trip_gives_identical_logits(tmp_path):
    vocab = _vocab()
    torch.manual_seed(0)
    pol = SmartPolicy(ModelConfig.preset("nano", vocab_size=32, use_goal=True), vocab).eval()
    path = save_checkpoint(tmp_path / "p.pt", pol, vocab, {"step": 7})
    loaded, v2, extra = load_policy(path)
    assert extra == {"step": 7} and loaded.cfg == pol.cfg and not loaded.training
    assert torch.equal(v2.traj, vocab.traj)
    inp = synthetic_inputs(vocab, num_agents=4)
    with torch.no_grad():
        assert torch.equal(pol(inp), loaded(inp))
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temporary file


def test_vocab_and_checkpoint_mismatches_are_config_errors(tmp_path):
    vocab = _vocab()
    pol = SmartPolicy(ModelConfig.preset("nano", vocab_size=32), vocab)
    path = save_checkpoint(tmp_path / "p.pt", pol, vocab)
    with pytest.raises(ConfigError, match="different vocabulary"):
        load_policy(path, vocab=_vocab(seed=1))
    with pytest.raises(ConfigError, match=r"vocabulary of shape \(3, 32, 6, 3\)"):
        load_policy(path, vocab=_vocab(k=16))
    with pytest.raises(ConfigError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="junk.pt is not readable"):
        load_policy(tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="K=16 tokens but model_config.vocab_size=32"):
        save_checkpoint(tmp_path / "q.pt", pol, _vocab(k=16))


def test_grbo_rollout_writes_wosac_shaped_npz(tmp_path):
    data = shared_dir() / "data" / "womd" / "gpudrive_bada21415c031740.tfrecord"
    if not data.is_file():
        pytest.skip("../shared/data/womd not present")
    from grbo.cli.main import main
    from grbo.data.womd import read_scenarios

    vocab = MotionVocab.default()
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "nano.pt", SmartPolicy(ModelConfig.preset("nano"), vocab), vocab)
    out = tmp_path / "ro.npz"
    args = ["rollout", "--checkpoint", str(ckpt), "--data", str(data), "--rollouts", "4", "--out", str(out),
            "--seed", "3", "--device", "cpu"]
    assert main(args) == 0
    z = np.load(out)
    scn = next(iter(read_scenarios(data)))
    sim = scn.agents.sim_mask[0]
    a = int(sim.sum())
    for key in ("x", "y", "z", "heading"):
        assert z[key].shape == (4, a, 80) and z[key].dtype == np.float32
    assert np.array_equal(z["object_id"], scn.agents.object_id[0, sim].numpy())
    assert str(z["scenario_id"]) == scn.scenario_id[0] == "bada21415c031740"
    # the first step lies within the longest 0.1 s token move (plus quantisation) of step 10's log
    reach = float(vocab.traj[:, :, 1, :2].norm(dim=-1).max()) + 0.2
    xy10 = scn.agents.xy[0, sim, 10].numpy()
    step1 = np.linalg.norm(np.stack([z["x"][:, :, 0], z["y"][:, :, 0]], -1) - xy10, axis=-1)
    assert step1.max() < reach and np.median(step1) < 1.0
    assert np.allclose(z["z"], scn.agents.xyz[0, sim, 10, 2].numpy()[None, :, None])
    # the same seed repeats the file
    out2 = tmp_path / "ro2.npz"
    assert main(args[:-5] + [str(out2), "--seed", "3", "--device", "cpu"]) == 0
    assert np.array_equal(np.load(out2)["x"], z["x"])
    assert main(["rollout", "--checkpoint", str(tmp_path / "nope.pt"), "--data", str(data),
                 "--out", str(tmp_path / "x.npz")]) == 2


def test_grbo_rollout_workers_write_the_same_files_as_one_process(tmp_path):
    womd = shared_dir() / "data" / "womd"
    names = ["gpudrive_bada21415c031740", "smart_1ce0b4bbd35a6ad1", "smart_1d71990efc3c6c0e"]
    if not womd.is_dir():
        pytest.skip("../shared/data/womd not present")
    from grbo.cli.main import main

    vocab = MotionVocab.default()
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "nano.pt", SmartPolicy(ModelConfig.preset("nano"), vocab), vocab)
    data = [str(womd / f"{n}.tfrecord") for n in names]
    base = ["rollout", "--checkpoint", str(ckpt), "--data", *data, "--rollouts", "3", "--seed", "5", "--device", "cpu"]
    assert main([*base, "--out", str(tmp_path / "one")]) == 0
    threads = torch.get_num_threads()
    assert main([*base, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    assert torch.get_num_threads() == threads  # the reading process ran on one thread meanwhile
    for n in names:
        sid = n.split("_", 1)[1]
        a, b = np.load(tmp_path / "one" / f"{sid}.npz"), np.load(tmp_path / "two" / f"{sid}.npz")
        assert a["x"].shape[0] == 3 and a["x"].shape[1] > 0
        for key in ("x", "y", "heading", "object_id"):
            assert np.array_equal(a[key], b[key]), (n, key)
    assert main([*base, "--out", str(tmp_path / "x"), "--workers", "0"]) == 2
    bad = [a if a != str(ckpt) else str(tmp_path / "nope.pt") for a in base]
    assert main([*bad, "--out", str(tmp_path / "x"), "--workers", "2"]) == 2  # one message, the pool stops
    assert not (tmp_path / "x").exists()


def test_rollout_workers_get_each_windows_largest_scenes_first():
    from types import SimpleNamespace

    from grbo.cli.cmd_rollout import largest_first

    sizes = [3, 9, 1, 7, 5, 2, 8]
    scenes = [SimpleNamespace(agents=SimpleNamespace(sim_mask=torch.ones(1, n, dtype=torch.bool)), n=n) for n in sizes]
    pulled = []

    def stream():
        for s in scenes:
            pulled.append(s.n)
            yield s

    gen = largest_first(stream(), 3)
    first = [next(gen).n for _ in range(3)]
    assert first == [9, 3, 1] and pulled == [3, 9, 1]  # holds one window, not the whole stream
    assert [s.n for s in gen] == [7, 5, 2, 8]
