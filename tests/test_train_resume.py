"""Pre-training kill-and-resume: the resumed run reproduces the loss sequence; atomic checkpoints."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import lightning as L
import pytest
import torch
from _train_helpers import CONFIGS, MICRO, VOCAB_SIZE, build_test_vocab, losses, make_cfg, read_log

from grbo.train.config import PretrainConfig, load_config
from grbo.train.loop import AtomicCheckpointIO, run_pretrain


@pytest.fixture(scope="module")
def vocab_path(tmp_path_factory) -> Path:
    return build_test_vocab(tmp_path_factory.mktemp("vocab") / "v128.npz")


class _Kill(L.Callback):
    """Raise right before the batch of ``global_step == at`` (after the checkpoint of step ``at``)."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == self.at:
            raise RuntimeError(f"killed at step {self.at}")


def test_killed_and_resumed_run_reproduces_the_loss_sequence(vocab_path, tmp_path):
    # dropout and history dropping stay on (RNG state must be restored), 4 scenes in batches of 2:
    # the kill at step 3 falls in the middle of epoch 1, so the data order must resume mid-epoch
    common = [*MICRO, "model.dropout=0.1", "model.hist_drop_prob=0.1", "optim.label_smoothing=0.1",
              "data.batch_size=2", "trainer.max_steps=6", "trainer.checkpoint_every=3",
              "optim.warmup_steps=2"]
    full = run_pretrain(make_cfg(vocab_path, tmp_path / "full", *common))
    ref = losses(read_log(tmp_path / "full")[0])
    assert sorted(ref) == list(range(6)) and full.global_step == 6

    cfg = make_cfg(vocab_path, tmp_path / "killed", *common)
    with pytest.raises(RuntimeError, match="killed at step 3"):
        run_pretrain(cfg, callbacks=[_Kill(3)])
    ckpt = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file() and torch.load(ckpt, weights_only=False)["global_step"] == 3
    resumed = run_pretrain(cfg, resume=True)
    first, second = (losses(rows) for rows in read_log(tmp_path / "killed"))
    assert sorted(first) == [0, 1, 2] and sorted(second) == [3, 4, 5] and resumed.global_step == 6
    got = {**first, **second}
    assert all(math.isclose(got[s], ref[s], rel_tol=0, abs_tol=1e-6) for s in range(6)), (got, ref)
    assert len({round(v, 6) for v in ref.values()}) == 6  # the sequence really moves


def test_checkpoints_are_complete_and_written_atomically(vocab_path, tmp_path):
    out = tmp_path / "run"
    res = run_pretrain(make_cfg(vocab_path, out, *MICRO, "trainer.max_steps=2", "trainer.checkpoint_every=1"))
    ckpt = torch.load(res.last_checkpoint, weights_only=False)
    assert {"state_dict", "optimizer_states", "lr_schedulers", "loops", "grbo"} <= set(ckpt)
    assert {"torch", "numpy", "python"} <= set(ckpt["grbo"]["rng"])
    assert (out / "checkpoints" / "step0000002.ckpt").is_file()
    assert load_config(PretrainConfig, out / "checkpoints" / "config.yaml") == make_cfg(
        vocab_path, out, *MICRO, "trainer.max_steps=2", "trainer.checkpoint_every=1")
    # a save that fails half-way leaves the previous file intact and no temporary behind
    io = AtomicCheckpointIO("x: 1\n")
    before = res.last_checkpoint.read_bytes()
    with pytest.raises((AttributeError, TypeError, pickle.PicklingError)):
        io.save_checkpoint({"bad": lambda: None}, res.last_checkpoint)  # lambdas do not pickle
    assert res.last_checkpoint.read_bytes() == before
    assert not [p for p in res.last_checkpoint.parent.iterdir() if p.name.endswith(".tmp")]




@pytest.mark.slow
def test_cpu_ddp_pretraining_runs_two_processes(tmp_path):
    """`grbo pretrain` with two DDP processes on the CPU (gloo), as the README suggests for small CPUs:
    each rank trains on its own half of every batch, rank 0 exports the policy."""
    import os
    import subprocess
    import sys

    from grbo.model.checkpoint import load_policy

    vocab = build_test_vocab(tmp_path / "vocab.npz")
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "grbo", "pretrain", "--config", str(CONFIGS / "experiment" / "pretrain_overfit4.yaml"),
           f"vocab={vocab}", f"model.vocab_size={VOCAB_SIZE}", "data.synthetic.density=0.5", *MICRO,
           "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp", "data.batch_size=2",
           "trainer.max_steps=3", "trainer.log_every=1", "trainer.progress_bar=false", "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_log(out)[-1]
    assert [int(r["step"]) for r in rows] == [0, 1, 2]
    assert all(math.isfinite(float(r["train/loss"])) for r in rows)
    policy, _, meta = load_policy(out / "policy.pt")
    assert meta["global_step"] == 3
