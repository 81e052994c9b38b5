"""The shared post-training loop: resume after a kill, NaN/inf detection, all three methods, the
CLI and the curve plots (tiny untrained policy on synthetic scenes; seconds each)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from _posttrain_helpers import small_config, synthetic_scenes, tiny_policy

from grbo.errors import ConfigError
from grbo.train.posttrain import NonFiniteError, posttrain
from grbo.train.posttrain_log import TIMING_PREFIXES, choose_subset


@pytest.fixture(scope="module")
def setup():
    scenes = synthetic_scenes(3, seed=11, max_agents=6)
    policy, vocab = tiny_policy(scenes)
    return scenes, policy, vocab


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if not k.startswith(TIMING_PREFIXES)} for r in rows]


class _Kill(Exception):
    pass


def test_killed_and_resumed_run_logs_the_same_sequence(setup, tmp_path):
    scenes, policy, vocab = setup
    cfg = small_config(epochs=3, subset=0.7)  # 2 of 3 scenes, 1 iteration per epoch
    full = posttrain(cfg, (policy, vocab), tmp_path / "full", scenes=scenes, progress=False)
    assert len(_rows(full.run_dir)) == 3

    def kill_after_two(iteration, rows):
        if iteration == 2:
            raise _Kill

    with pytest.raises(_Kill):
        posttrain(cfg, (policy, vocab), tmp_path / "part", scenes=scenes, on_iteration=kill_after_two,
                  progress=False)
    assert len(_rows(tmp_path / "part")) == 2 and not (tmp_path / "part" / "final.ckpt").exists()
    resumed = posttrain(cfg, (policy, vocab), tmp_path / "part", scenes=scenes, resume=True, progress=False)
    a, b = _rows(full.run_dir), _rows(resumed.run_dir)
    assert a == b  # every logged value, as text, identical
    assert float(a[-1]["train/kl"]) > 0  # the policy did move away from the reference
    wa = torch.load(full.checkpoint, weights_only=False)["state_dict"]
    wb = torch.load(resumed.checkpoint, weights_only=False)["state_dict"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # the subset is saved with the run, and is what choose_subset gives
    ids = [s.scenario_id[0] for s in scenes]
    saved = (full.run_dir / "subset.txt").read_text().split()
    assert saved == [ids[i] for i in choose_subset(ids, 0.7, 0)] and len(saved) == 2


def test_resume_with_a_changed_config_is_refused(setup, tmp_path):
    scenes, policy, vocab = setup
    cfg = small_config(epochs=1)
    posttrain(cfg, (policy, vocab), tmp_path / "r", scenes=scenes, progress=False)
    with pytest.raises(ConfigError, match="beta"):
        posttrain(small_config(epochs=1, beta=0.5), (policy, vocab), tmp_path / "r", scenes=scenes, resume=True,
                  progress=False)


def test_nan_loss_and_nan_gradients_stop_the_run_naming_the_step(setup, tmp_path, monkeypatch):
    scenes, policy, vocab = setup
    from grbo.train.grbo import GRBOMethod

    real_loss = GRBOMethod.loss
    calls = {"n": 0}

    def nan_loss(self, batch, ppo_epoch):
        loss, stats = real_loss(self, batch, ppo_epoch)
        calls["n"] += 1
        return (loss * math.nan if calls["n"] > 2 else loss), stats  # 2 micro-batches per step

    monkeypatch.setattr(GRBOMethod, "loss", nan_loss)
    with pytest.raises(NonFiniteError, match=r"optimiser step 1 \(iteration 1, micro-batch 0\): loss is nan"):
        posttrain(small_config(epochs=3), (policy, vocab), tmp_path / "nan", scenes=scenes, progress=False)

    def nan_grad(self, batch, ppo_epoch):
        loss, stats = real_loss(self, batch, ppo_epoch)
        p = next(q for q in self.policy.parameters() if q.requires_grad)
        return loss + torch.sqrt(p.sum() * 0.0), stats  # value unchanged, gradient 0 * inf = nan

    monkeypatch.setattr(GRBOMethod, "loss", nan_grad)
    with pytest.raises(NonFiniteError, match=r"optimiser step 0 \(iteration 0\): gradient norm is nan"):
        posttrain(small_config(epochs=1), (policy, vocab), tmp_path / "nang", scenes=scenes, progress=False)


@pytest.mark.parametrize("method", ["catk", "reinforce"])
def test_baselines_run_on_the_shared_loop(setup, tmp_path, method):
    scenes, policy, vocab = setup
    out = posttrain(small_config(method=method, epochs=1, freeze=None), (policy, vocab), tmp_path / method,
                    scenes=scenes, progress=False)
    row = out.last_row
    assert 0.0 <= row["rollout/collision_rate"] <= 1.0 and math.isfinite(row["train/loss"])
    assert math.isfinite(row["train/grad_norm"]) and row["train/grad_norm"] > 0
    if method == "catk":
        assert 0 < row["train/ce"] < math.log(vocab.size) * 2 and 0 <= row["train/recovery_acc"] <= 1
    from grbo.model.checkpoint import load_policy

    post, _, extra = load_policy(out.checkpoint)
    assert extra["posttrain"]["method"] == method
    # the frozen map encoder (CAT-K's default freeze list) did not move; the head did
    before, after = policy.state_dict(), post.state_dict()
    assert torch.equal(before["map_token_emb.0.weight"], after["map_token_emb.0.weight"])
    assert not torch.equal(before["head.3.weight"], after["head.3.weight"])


def test_cli_posttrain_then_plot(setup, tmp_path):
    scenes, policy, vocab = setup
    from grbo.cli.main import main
    from grbo.model.checkpoint import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "init.ckpt", policy, vocab)
    args = ["posttrain", "--method", "grbo", "--init", str(ckpt), "--out", str(tmp_path / "run"), "--quiet",
            "device=cpu", "group_size=2", "top_k=4", "effective_batch=1", "micro_batch=1", "epochs=1",
            "data.synthetic={num_scenes: 2, seed: 11}", "data.subset=0.5", "data.max_agents=6", "freeze=[]"]
    assert main(args) == 0
    assert (tmp_path / "run" / "final.ckpt").is_file() and (tmp_path / "run" / "tb").is_dir()
    # a second run with another beta, then curves and the beta sweep of both
    assert main([*args[:6], str(tmp_path / "run2"), *args[7:], "beta=0.02"]) == 0
    assert main(["plot", str(tmp_path / "run"), str(tmp_path / "run2"), "--out", str(tmp_path / "plots")]) == 0
    names = {p.name for p in (tmp_path / "plots").glob("*.png")}
    assert {"rollout_collision_rate.png", "train_kl.png", "train_clip_frac.png", "train_entropy_norm.png",
            "train_grad_norm.png", "overview.png", "beta_sweep.png"} <= names
    assert main(["posttrain", "--init", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "x")]) == 2
