"""PosttrainConfig: the paper's defaults, the YAML profiles, and clear errors for bad values."""

from __future__ import annotations

from pathlib import Path

import pytest

from grbo.errors import ConfigError
from grbo.train.config import load_config
from grbo.train.posttrain_config import PosttrainConfig

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs" / "train").glob("posttrain_*.yaml"))


def test_defaults_are_the_papers():
    c = PosttrainConfig()
    assert (c.method, c.group_size, c.beta, c.eps_low, c.eps_high) == ("grbo", 8, 0.1, 0.2, 0.4)
    assert (c.epochs, c.data.subset, c.effective_batch, c.normalize_std, c.ppo_epochs) == (10, 0.1, 80, False, 1)
    assert (c.reward.collision, c.reward.offroad, c.reward.realism) == (1.0, 0.0, 0.0)
    assert c.accumulation == 20  # 80 scenes in micro-batches of 4


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_posttrain_yaml_loads(path):
    cfg = load_config(PosttrainConfig, path, ["seed=3"])
    assert cfg.seed == 3 and cfg.method in path.name


def test_bad_values_name_the_key():
    with pytest.raises(ConfigError, match="group_size=1"):
        load_config(PosttrainConfig, None, ["group_size=1"])
    with pytest.raises(ConfigError, match="unknown key reward.colision"):
        load_config(PosttrainConfig, None, ["reward.colision=2"])
    with pytest.raises(ConfigError, match="method='ppo'"):
        load_config(PosttrainConfig, None, ["method=ppo"])
    with pytest.raises(ConfigError, match="subset"):
        load_config(PosttrainConfig, None, ["data.subset=1.5"])
    # REINFORCE needs no group: G = 1 is allowed there
    assert load_config(PosttrainConfig, None, ["method=reinforce", "group_size=1"]).group_size == 1
