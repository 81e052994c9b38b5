"""Shared helpers of the pre-training tests (tests/test_train_imitation.py, test_train_resume.py)."""

from __future__ import annotations

import csv
from pathlib import Path

from grbo.train.config import PretrainConfig, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
VOCAB_SIZE = 128
# A deliberately small model for the loop-mechanics tests (resume, NaN, mismatch): speed only.
MICRO = ["model.hidden_dim=16", "model.num_heads=2", "model.head_dim=8", "model.num_map_layers=1",
         "model.num_agent_layers=1", "model.num_freq_bands=4", "model.pl2pl_max_neighbors=8",
         "model.pl2a_max_neighbors=8", "model.a2a_max_neighbors=8"]


def build_test_vocab(path: Path) -> Path:
    """A 128-token vocabulary built from the 4 synthetic training scenes."""
    from grbo.data.synth import generate
    from grbo.tokens.build import BuildConfig, build_vocab

    build_vocab(list(generate(4, 0, density=0.5)), BuildConfig(size=VOCAB_SIZE, fill_pool=20_000)).save(path)
    return path


def make_cfg(vocab: Path, out: Path, *extra: str) -> PretrainConfig:
    """The overfit4 experiment config on the test vocabulary, writing to ``out``."""
    return load_config(PretrainConfig, CONFIGS / "experiment" / "pretrain_overfit4.yaml", [
        f"vocab={vocab}", f"model.vocab_size={VOCAB_SIZE}", "data.synthetic.density=0.5",
        f"trainer.out_dir={out}", *extra])


def read_log(out: Path) -> list[list[dict[str, str]]]:
    """Per-step rows of every CSV version (one per start/resume) of a run folder."""
    files = sorted((out / "csv").glob("version_*/metrics.csv"),
                   key=lambda p: int(p.parent.name.split("_")[1]))
    return [[r for r in csv.DictReader(open(f)) if r.get("train/loss")] for f in files]


def losses(rows: list[dict[str, str]]) -> dict[int, float]:
    return {int(r["step"]): float(r["train/loss"]) for r in rows}
