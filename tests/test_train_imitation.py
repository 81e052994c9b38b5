"""Imitation pre-training end to end: overfitting, NaN stop, vocabulary/model mismatch on resume,
the CLI with TFRecords and validation, the LR schedule."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from _train_helpers import CONFIGS, MICRO, VOCAB_SIZE, build_test_vocab, make_cfg, read_log

from grbo.errors import ConfigError
from grbo.tokens.vocab import MotionVocab
from grbo.train.config import PretrainConfig, load_config
from grbo.train.imitation import ImitationModule, NonFiniteLossError, WarmupCosine
from grbo.train.loop import run_pretrain


@pytest.fixture(scope="module")
def vocab_path(tmp_path_factory) -> Path:
    return build_test_vocab(tmp_path_factory.mktemp("vocab") / "v128.npz")


def test_nan_loss_stops_with_the_step(vocab_path, tmp_path, monkeypatch):
    real = ImitationModule.compute_loss

    def poisoned(self, batch):
        out = real(self, batch)
        if self.global_step == 2:
            object.__setattr__(out, "loss", out.loss * float("nan"))
        return out

    monkeypatch.setattr(ImitationModule, "compute_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"non-finite training loss \(nan\) at step 2"):
        run_pretrain(make_cfg(vocab_path, tmp_path / "nan", *MICRO, "trainer.max_steps=4"))


def test_resume_with_another_vocabulary_or_model_is_refused(vocab_path, tmp_path):
    from grbo.tokens.vocab import MotionVocab

    out = tmp_path / "run"
    run_pretrain(make_cfg(vocab_path, out, *MICRO, "trainer.max_steps=1"))
    v = MotionVocab.load(vocab_path)
    other = tmp_path / "other.npz"
    MotionVocab.from_traj(v.traj * 1.01).save(other)
    with pytest.raises(ConfigError, match="another vocabulary"):
        run_pretrain(make_cfg(other, out, *MICRO, "trainer.max_steps=2"), resume=True)
    with pytest.raises(ConfigError, match=r"model\.hidden_dim=16 in the checkpoint, 24 in the config"):
        cfg = make_cfg(vocab_path, out, *MICRO, "model.hidden_dim=24", "trainer.max_steps=2")
        run_pretrain(cfg, resume=True)
    with pytest.raises(ConfigError, match="no checkpoint at"):
        run_pretrain(make_cfg(vocab_path, tmp_path / "empty", *MICRO), resume=True)
    # memory options change what training stores, not the model: a resume may switch them
    res = run_pretrain(make_cfg(vocab_path, out, *MICRO, "model.recompute_attention=true", "trainer.max_steps=2"),
                       resume=True)
    assert res.global_step == 2 and math.isfinite(res.metrics["train/loss"])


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


# Measured (CPU, seed 0): loss 4.8 -> 1.84 and accuracy 0.00 -> 0.547 over the 40 steps.
LOSS_BOUND, ACC_BOUND = 2.0, 0.53


@pytest.mark.slow
@pytest.mark.parametrize("extra", [("model.edge_table_size=0",), (), ("model.edge_table_size=1024",)],
                         ids=["exact", "verified_tables", "tables_1024"])
def test_overfitting_four_synthetic_scenes(vocab_path, tmp_path, extra):
    # 4 scenes, one batch of 4 per step. Chance level is ln(128) = 4.85 nats; always predicting the
    # most frequent (stationary) token scores about 0.45 accuracy on these scenes. Training through
    # the edge tables (the default verified ones, and unchecked 1024-point ones) must learn as well
    # as the exact per-edge embeddings.
    res = run_pretrain(make_cfg(vocab_path, tmp_path / "overfit", *OVERFIT, *extra))
    rows = read_log(tmp_path / "overfit")[0]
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


def test_bf16_mixed_precision_trains(vocab_path, tmp_path):
    res = run_pretrain(make_cfg(vocab_path, tmp_path / "bf16", *MICRO, "trainer.max_steps=2",
                                "trainer.precision=bf16"))
    loss = [float(r["train/loss"]) for r in read_log(tmp_path / "bf16")[0]]
    assert res.global_step == 2 and len(loss) == 2 and all(math.isfinite(v) for v in loss)


def test_loss_of_the_trimmed_pass_equals_the_full_next_token_loss(vocab_path, tmp_path):
    """compute_loss runs slots 0 .. 16 and the head on the loss entries only: the same loss,
    accuracy and count as ``next_token_loss`` over the logits of a full 18-slot pass."""
    import torch

    from grbo.data.synth import generate
    from grbo.model.inputs import build_inputs
    from grbo.tokens.match import tokenize
    from grbo.train.data import collate_samples, filter_far_from_av, prepare_sample
    from grbo.train.losses import next_token_loss

    cfg = make_cfg(vocab_path, tmp_path / "eq", "model.dropout=0.0", "model.hist_drop_prob=0.0")
    torch.manual_seed(0)
    module = ImitationModule(cfg, MotionVocab.load(vocab_path)).train()
    gen = torch.Generator().manual_seed(0)
    batch = collate_samples([prepare_sample(s, cfg.data, gen) for s in generate(3, 5, density=0.5)])
    trimmed = module.compute_loss(batch)
    scn = batch.scene
    tokens = filter_far_from_av(tokenize(scn, module.vocab), scn, cfg.data.max_av_distance)
    logits = module.policy(build_inputs(scn, module.vocab, tokens))
    assert logits.shape[2] == 18
    full = next_token_loss(logits, tokens.token, tokens.valid, batch.train_mask & scn.agents.mask,
                           label_smoothing=cfg.optim.label_smoothing)
    assert int(trimmed.count) == int(full.count) > 100
    assert abs(float(trimmed.loss.detach()) - float(full.loss.detach())) < 1e-5
    assert abs(float(trimmed.accuracy) - float(full.accuracy)) < 1e-6
