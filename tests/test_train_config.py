"""Config loading: every shipped YAML, unknown keys, bad values, overrides, base chains, round trip."""

from __future__ import annotations

from pathlib import Path

import pytest

from grbo.errors import ConfigError
from grbo.model.config import ModelConfig
from grbo.train.config import (
    DataConfig,
    OptimConfig,
    PretrainConfig,
    SynthSpec,
    TrainerConfig,
    load_config,
    save_config,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

def _root(path: Path) -> Path:
    """The first file of a ``base:`` chain (its name says which config class reads the chain)."""
    import yaml

    while isinstance(base := (yaml.safe_load(path.read_text()) or {}).get("base"), str):
        path = path.parent / base
    return path


def _schema(path: Path) -> type:
    """Which dataclass reads a YAML under configs/: by folder (model/) or the root file's name."""
    root = _root(path)
    if root.parent.name == "model":
        return ModelConfig
    if root.stem.startswith("pretrain"):
        return PretrainConfig
    if root.stem.startswith("posttrain"):
        from grbo.train.posttrain_config import PosttrainConfig

        return PosttrainConfig
    raise AssertionError(f"{path}: no config class is known for this file; add it to _schema")


def _load(path: Path) -> object:
    cls = _schema(path)
    try:
        return load_config(cls, path)
    except ConfigError as e:  # pipeline profiles leave the scenes to the caller
        if cls is not PretrainConfig or "no training scenes" not in str(e):
            raise
        return load_config(cls, path, ["data.synthetic={num_scenes: 1}"])


def test_every_yaml_under_configs_loads():
    files = sorted(CONFIGS.rglob("*.yaml"))
    loaded = {p.name: _load(p) for p in files}
    assert {"nano.yaml", "mini.yaml", "tiny.yaml", "pretrain_nano.yaml", "pretrain_mini.yaml",
            "pretrain_tiny.yaml", "pretrain_overfit4.yaml"} <= set(loaded)
    # the model YAMLs spell out exactly the presets
    for name in ("nano", "mini", "tiny"):
        assert loaded[f"{name}.yaml"] == ModelConfig.preset(name)
    assert loaded["pretrain_mini.yaml"].model == ModelConfig.preset("mini")
    tiny = loaded["pretrain_tiny.yaml"]
    assert tiny.model == ModelConfig.preset("tiny")
    assert (tiny.trainer.strategy, tiny.trainer.devices, tiny.trainer.precision) == ("ddp", 8, "bf16")
    # a base chain two files deep: overfit4 -> synth_smoke -> pretrain_nano
    over = loaded["pretrain_overfit4.yaml"]
    assert over.data.synthetic == SynthSpec(num_scenes=4, seed=0) and over.data.train == ()
    assert over.optim.label_smoothing == 0.0 and over.optim.grad_clip == 0.5  # inherited from nano
    assert over.model.dropout == 0.0 and over.model.hidden_dim == 64


def test_unknown_key_names_key_and_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("optim:\n  lr: 1.0e-4\n  learning_rate: 3\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*unknown key optim\.learning_rate"):
        load_config(PretrainConfig, f)
    f.write_text("modle:\n  preset: nano\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*unknown key modle"):
        load_config(PretrainConfig, f)
    f.write_text("model:\n  hidden: 3\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*unknown key model\.hidden"):
        load_config(PretrainConfig, f)


@pytest.mark.parametrize("text,pattern", [
    ("optim: {lr: -0.1}", r"optim\.lr=-0\.1: need 0 < lr < 1"),
    ("optim: {grad_clip: fast}", r"optim\.grad_clip='fast': expected float"),
    ("data: {batch_size: 0}", r"data\.batch_size=0: need >= 1"),
    ("data: {batch_size: 2.5}", r"data\.batch_size=2\.5: expected int"),
    ("trainer: {precision: fp16}", r"trainer\.precision='fp16': expected one of \['fp32', 'bf16'\]"),
    ("trainer: {seed: yes}", r"trainer\.seed=True: expected int"),
    ("model: {preset: huge}", r"model\.preset='huge'"),
    ("model: {dropout: 1.5}", r"model\.\S*dropout=1\.5"),
    ("optim: {betas: [0.9]}", r"optim\.betas=\[0\.9\]: expected 2 values"),
    ("data: {train: [a.tfrecord], synthetic: {num_scenes: 2}}",
     r"data\.train=\['a\.tfrecord'\], synthetic=Synth"),
    ("data: {batch_size: 3}", r"data: no training scenes"),
])
def test_bad_values_name_key_and_file(tmp_path, text, pattern):
    f = tmp_path / "cfg.yaml"
    f.write_text(text + "\n" + ("" if "data:" in text else "data: {synthetic: {num_scenes: 2}}\n"))
    with pytest.raises(ConfigError, match=r"cfg\.yaml.*" + pattern):
        load_config(PretrainConfig, f)


def test_dotted_overrides_apply_and_are_checked():
    base = CONFIGS / "train" / "pretrain_nano.yaml"
    cfg = load_config(PretrainConfig, base, ["optim.lr=1e-4", "model.preset=mini", "trainer.max_steps=7",
                                             "data.train=[x.tfrecord,y/]", "trainer.precision=bf16"])
    assert cfg.optim.lr == pytest.approx(1e-4)  # YAML 1.1 reads "1e-4" as a string; floats accept it
    assert cfg.model == ModelConfig.preset("mini")
    assert cfg.trainer.max_steps == 7 and cfg.trainer.precision == "bf16"
    assert cfg.data.train == ("x.tfrecord", "y/")
    assert cfg.optim.weight_decay == 0.01  # untouched fields keep the file's values
    # preset first, then explicit fields on top
    mixed = load_config(PretrainConfig, base, ["model.preset=tiny", "model.dropout=0.0"])
    assert mixed.model == ModelConfig.preset("tiny", dropout=0.0)
    with pytest.raises(ConfigError, match=r"unknown key optim\.lrr"):
        load_config(PretrainConfig, base, ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="expected dotted.key=value"):
        load_config(PretrainConfig, base, ["optim.lr"])
    with pytest.raises(ConfigError, match=r"trainer\.devices=0: need >= 1"):
        load_config(PretrainConfig, base, ["trainer.devices=0"])


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(PretrainConfig, CONFIGS / "train" / "pretrain_tiny.yaml", ["optim.warmup_steps=12"])
    path = save_config(cfg, tmp_path / "resolved.yaml")
    again = load_config(PretrainConfig, path)
    assert again == cfg
    assert "warmup_steps: 12" in path.read_text()


def test_defaults_are_the_reference_recipe():
    o, t = OptimConfig(), TrainerConfig()
    assert (o.lr, o.weight_decay, o.grad_clip) == (5e-4, 0.01, 0.5)
    assert (o.label_smoothing, o.min_lr_ratio) == (0.1, 0.01)
    assert t.precision == "fp32" and t.strategy == "auto"
    d = DataConfig(synthetic=SynthSpec())
    assert (d.max_av_distance, d.train_mask_radius) == (150.0, 100.0)
    assert (d.train_max_num, d.train_min_future) == (32, 5)


def test_missing_file_and_base_loop(tmp_path):
    with pytest.raises(ConfigError, match="config file not found: .*nope.yaml"):
        load_config(PretrainConfig, tmp_path / "nope.yaml")
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="loops back"):
        load_config(PretrainConfig, tmp_path / "a.yaml")


def test_cli_prints_resolved_config_and_reports_bad_keys(capsys):
    from grbo.cli.main import main

    f = str(CONFIGS / "train" / "pretrain_nano.yaml")
    assert main(["pretrain", "--config", f, "optim.lr=2e-4", "--out", "runs/x", "--print-config"]) == 0
    text = capsys.readouterr().out
    assert "lr: 0.0002" in text and "out_dir: runs/x" in text
    assert main(["pretrain", "--config", f, "optim.lrr=1"]) == 2
    err = capsys.readouterr().err
    assert "grbo pretrain: error:" in err and "pretrain_nano.yaml" in err and "optim.lrr" in err


def test_cpu_ddp_ranks_split_the_cores(tmp_path, monkeypatch):
    import torch

    from grbo.hardware import cpu_count
    from grbo.train.loop import build_trainer

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    try:
        sets = [f"trainer.out_dir={tmp_path}", "trainer.accelerator=cpu", "data.synthetic={num_scenes: 2}",
                "trainer.devices=2", "trainer.strategy=ddp"]
        cfg = load_config(PretrainConfig, None, sets)
        build_trainer(cfg)  # no processes start before fit
        assert torch.get_num_threads() == max(1, cpu_count() // 2)
        mine = cpu_count() // 2 + 1  # not what the split gives
        torch.set_num_threads(mine)
        monkeypatch.setenv("OMP_NUM_THREADS", str(mine))  # the user's choice is kept
        build_trainer(cfg)
        assert torch.get_num_threads() == mine
    finally:
        torch.set_num_threads(before)
