"""Shared fixtures: where ../shared is, and a tiny untrained checkpoint for CLI / pipeline tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[2] / "shared"
WOMD = SHARED / "data" / "womd"


def tiny_model_config(vocab_size: int = 64):
    from grbo.model.config import ModelConfig

    return ModelConfig(vocab_size=vocab_size, hidden_dim=16, num_heads=2, head_dim=8, num_map_layers=1,
                       num_agent_layers=1, num_freq_bands=4, pl2pl_max_neighbors=8, pl2a_max_neighbors=8,
                       a2a_max_neighbors=8, pl2pl_radius=5.0, pl2a_radius=10.0, a2a_radius=10.0, dropout=0.0)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """An untrained SmartPolicy with a tiny config and every 32nd token of the shipped vocabulary
    (64 tokens spread over its range)."""
    from grbo.model.checkpoint import save_checkpoint
    from grbo.model.policy import SmartPolicy
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.from_traj(MotionVocab.default().traj[:, ::32], {"subset_of": "default", "stride": 32})
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", SmartPolicy(tiny_model_config(64), vocab))
