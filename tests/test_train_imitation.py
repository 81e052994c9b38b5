"""Imitation pre-training end to end: overfitting, kill-and-resume reproducibility, atomic
checkpoints, NaN stop, vocabulary mismatch, LR schedule."""

from __future__ import annotations

import csv
import json
import math
import pickle
from pathlib import Path

import lightning as L
import pytest
import torch

from grbo.errors import ConfigError
from grbo.train.config import PretrainConfig, load_config
from grbo.train.imitation import ImitationModule, NonFiniteLossError, WarmupCosine
from grbo.train.loop import AtomicCheckpointIO, run_pretrain

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
VOCAB_SIZE = 128
# A deliberately small model for the loop-mechanics tests (resume, NaN, mismatch): speed only.
MICRO = ["model.hidden_dim=16", "model.num_heads=2", "model.head_dim=8", "model.num_map_layers=1",
         "model.num_agent_layers=1", "model.num_freq_bands=4", "model.pl2pl_max_neighbors=8",
         "model.pl2a_max_neighbors=8", "model.a2a_max_neighbors=8"]


@pytest.fixture(scope="module")
def vocab_path(tmp_path_factory) -> Path:
    """A 128-token vocabulary built from the 4 synthetic training scenes."""
    from grbo.data.synth import generate
    from grbo.tokens.build import BuildConfig, build_vocab

    path = tmp_path_factory.mktemp("vocab") / "v128.npz"
    build_vocab(list(generate(4, 0, density=0.5)), BuildConfig(size=VOCAB_SIZE, fill_pool=20_000)).save(path)
    return path


def _cfg(vocab: Path, out: Path, *extra: str) -> PretrainConfig:
    return load_config(PretrainConfig, CONFIGS / "experiment" / "pretrain_overfit4.yaml", [
        f"vocab={vocab}", f"model.vocab_size={VOCAB_SIZE}", "data.synthetic.density=0.5",
        f"trainer.out_dir={out}", *extra])


def _log(out: Path) -> list[list[dict[str, str]]]:
    """Per-step rows of every CSV version (one per start/resume) of a run folder."""
    files = sorted((out / "csv").glob("version_*/metrics.csv"),
                   key=lambda p: int(p.parent.name.split("_")[1]))
    return [[r for r in csv.DictReader(open(f)) if r.get("train/loss")] for f in files]


def _losses(rows: list[dict[str, str]]) -> dict[int, float]:
    return {int(r["step"]): float(r["train/loss"]) for r in rows}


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
    full = run_pretrain(_cfg(vocab_path, tmp_path / "full", *common))
    ref = _losses(_log(tmp_path / "full")[0])
    assert sorted(ref) == list(range(6)) and full.global_step == 6

    cfg = _cfg(vocab_path, tmp_path / "killed", *common)
    with pytest.raises(RuntimeError, match="killed at step 3"):
        run_pretrain(cfg, callbacks=[_Kill(3)])
    ckpt = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file() and torch.load(ckpt, weights_only=False)["global_step"] == 3
    resumed = run_pretrain(cfg, resume=True)
    first, second = (_losses(rows) for rows in _log(tmp_path / "killed"))
    assert sorted(first) == [0, 1, 2] and sorted(second) == [3, 4, 5] and resumed.global_step == 6
    got = {**first, **second}
    assert all(math.isclose(got[s], ref[s], rel_tol=0, abs_tol=1e-6) for s in range(6)), (got, ref)
    assert len({round(v, 6) for v in ref.values()}) == 6  # the sequence really moves


def test_checkpoints_are_complete_and_written_atomically(vocab_path, tmp_path):
    out = tmp_path / "run"
    res = run_pretrain(_cfg(vocab_path, out, *MICRO, "trainer.max_steps=2", "trainer.checkpoint_every=1"))
    ckpt = torch.load(res.last_checkpoint, weights_only=False)
    assert {"state_dict", "optimizer_states", "lr_schedulers", "loops", "grbo"} <= set(ckpt)
    assert {"torch", "numpy", "python"} <= set(ckpt["grbo"]["rng"])
    assert (out / "checkpoints" / "step0000002.ckpt").is_file()
    assert load_config(PretrainConfig, out / "checkpoints" / "config.yaml") == _cfg(
        vocab_path, out, *MICRO, "trainer.max_steps=2", "trainer.checkpoint_every=1")
    # a save that fails half-way leaves the previous file intact and no temporary behind
    io = AtomicCheckpointIO("x: 1\n")
    before = res.last_checkpoint.read_bytes()
    with pytest.raises((AttributeError, TypeError, pickle.PicklingError)):
        io.save_checkpoint({"bad": lambda: None}, res.last_checkpoint)  # lambdas do not pickle
    assert res.last_checkpoint.read_bytes() == before
    assert not [p for p in res.last_checkpoint.parent.iterdir() if p.name.endswith(".tmp")]


def test_nan_loss_stops_with_the_step(vocab_path, tmp_path, monkeypatch):
    real = ImitationModule.compute_loss

    def poisoned(self, batch):
        out = real(self, batch)
        if self.global_step == 2:
            object.__setattr__(out, "loss", out.loss * float("nan"))
        return out

    monkeypatch.setattr(ImitationModule, "compute_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"non-finite training loss \(nan\) at step 2"):
        run_pretrain(_cfg(vocab_path, tmp_path / "nan", *MICRO, "trainer.max_steps=4"))


def test_resume_with_another_vocabulary_or_model_is_refused(vocab_path, tmp_path):
    from grbo.tokens.vocab import MotionVocab

    out = tmp_path / "run"
    run_pretrain(_cfg(vocab_path, out, *MICRO, "trainer.max_steps=1"))
    v = MotionVocab.load(vocab_path)
    other = tmp_path / "other.npz"
    MotionVocab.from_traj(v.traj * 1.01).save(other)
    with pytest.raises(ConfigError, match="another vocabulary"):
        run_pretrain(_cfg(other, out, *MICRO, "trainer.max_steps=2"), resume=True)
    with pytest.raises(ConfigError, match=r"model\.hidden_dim=16 in the checkpoint, 24 in the config"):
        run_pretrain(_cfg(vocab_path, out, *MICRO, "model.hidden_dim=24", "trainer.max_steps=2"), resume=True)
    with pytest.raises(ConfigError, match="no checkpoint at"):
        run_pretrain(_cfg(vocab_path, tmp_path / "empty", *MICRO), resume=True)


def test_warmup_cosine_schedule_numbers():
    f = WarmupCosine(warmup=4, total=14, floor=0.01)
    assert [f(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert f(9) == pytest.approx(0.01 + 0.99 * 0.5)  # half-way through the cosine
    assert f(14) == pytest.approx(0.01) and f(100) == pytest.approx(0.01)


# Nano's widths (hidden 64, 4 x 8 heads) with fewer layers, Fourier bands and neighbours, so that
# overfitting fits in about a minute on one shared CPU core; no dropout, no label smoothing.
OVERFIT = ["model.num_map_layers=1", "model.num_agent_layers=2", "model.num_freq_bands=8",
           "model.pl2pl_max_neighbors=16", "model.pl2a_max_neighbors=16", "model.a2a_max_neighbors=8",
           "optim.lr=5e-3", "trainer.max_steps=40"]


# Measured (CPU, seed 0): loss 4.8 -> 1.73 and accuracy 0.00 -> 0.58 over the 40 steps.
LOSS_BOUND, ACC_BOUND = 2.0, 0.53


@pytest.mark.slow
def test_overfitting_four_synthetic_scenes(vocab_path, tmp_path):
    # 4 scenes, one batch of 4 per step. Chance level is ln(128) = 4.85 nats; always predicting the
    # most frequent (stationary) token scores about 0.45 accuracy on these scenes.
    res = run_pretrain(_cfg(vocab_path, tmp_path / "overfit", *OVERFIT))
    rows = _log(tmp_path / "overfit")[0]
    loss = [float(r["train/loss"]) for r in rows]
    acc = [float(r["train/acc"]) for r in rows]
    assert len(loss) == 40 and res.global_step == 40
    assert loss[0] > 4.5  # starts near chance
    assert min(loss[-5:]) < LOSS_BOUND, loss
    assert max(acc[-5:]) > ACC_BOUND, acc
    assert (res.out_dir / "policy.pt").is_file()


def test_cli_trains_from_tfrecords_with_validation_and_exports(vocab_path, tmp_path, capsys):
    from grbo.cli.main import main
    from grbo.data.synth import generate
    from grbo.data.womd import write_scenarios

    scenes = list(generate(4, 0, density=0.5))
    write_scenarios(tmp_path / "train.tfrecord", scenes[:3])
    write_scenarios(tmp_path / "val.tfrecord", scenes[3:])
    out = tmp_path / "run"
    rc = main(["pretrain", "--config", str(CONFIGS / "experiment" / "pretrain_overfit4.yaml"), *MICRO,
               f"vocab={vocab_path}", f"model.vocab_size={VOCAB_SIZE}", "data.synthetic=null",
               f"data.train=[{tmp_path / 'train.tfrecord'}]", f"data.val=[{tmp_path / 'val.tfrecord'}]",
               "data.in_memory=false", "data.batch_size=2", "trainer.max_steps=2", "trainer.val_every=2",
               "--out", str(out), "--json"])
    assert rc == 0
    text = capsys.readouterr().out
    summary = json.loads(text[text.index("{\n"):])
    assert summary["global_step"] == 2 and summary["policy"] == str(out / "policy.pt")
    rows = [r for r in csv.DictReader(open(out / "csv" / "version_0" / "metrics.csv"))]
    assert sum(1 for r in rows if r.get("train/loss")) == 2
    val = [float(r["val/loss"]) for r in rows if r.get("val/loss")]
    assert len(val) == 1 and 0.0 < val[0] < 10.0
    from grbo.model.checkpoint import load_policy

    policy, vocab, extra = load_policy(out / "policy.pt")
    assert vocab.size == VOCAB_SIZE and policy.cfg.hidden_dim == 16 and extra["global_step"] == 2
    assert extra["kind"] == "pretrain" and (out / "policy.yaml").is_file()
    assert load_config(PretrainConfig, out / "config.yaml").trainer.out_dir == str(out)
    assert list((out / "tensorboard").glob("version_0/events.out.tfevents.*"))
