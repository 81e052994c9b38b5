"""Training configs: typed frozen dataclasses, loaded from YAML with dotted ``key=value`` overrides.

The loader is generic (``load_config(cls, path, overrides)``) so every trainer reuses it:

- A YAML file is a mapping of the dataclass's fields; nested dataclasses are nested mappings. A file
  lists only what differs from the defaults. The reserved top-level key ``base: OTHER.yaml``
  (relative to the file) makes a file a diff over another file.
- A nested dataclass with a ``preset(name)`` classmethod (``ModelConfig``) may be given as
  ``{preset: mini, <field>: <value> ...}``: the preset first, then the listed fields on top.
- Unknown keys, values of the wrong type and out-of-range values raise ``ConfigError`` naming the
  dotted key and the file. Range checks live in each dataclass's ``__post_init__``.
- Overrides ``optim.lr=1e-4 model.preset=mini`` are parsed as YAML scalars and applied to the raw
  mapping before the dataclasses are built, so they are checked exactly like file values.
- ``save_config`` writes the resolved config (every field) atomically; it loads back to an equal
  object.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_text
from grbo.model.config import ModelConfig

T = TypeVar("T")
BASE_KEY = "base"
PRESET_KEY = "preset"


# ---- the pre-training config --------------------------------------------------------------------


def _require(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(msg)


@dataclass(frozen=True)
class SynthSpec:
    """Synthetic scenes from ``grbo.data.synth.generate(num_scenes, seed)``."""

    num_scenes: int = 4
    seed: int = 0
    density: float = 1.0  # multiplies the generator's traffic arrival rates (fewer agents below 1)

    def __post_init__(self) -> None:
        _require(self.num_scenes >= 1, f"num_scenes={self.num_scenes}: need >= 1")
        _require(self.density > 0, f"density={self.density}: need > 0")


@dataclass(frozen=True)
class DataConfig:
    """Where scenes come from and how they are batched and filtered (reference section 1.1)."""

    train: tuple[str, ...] = ()  # files, globs or folders of Scenario TFRecords (or a prepared cache)
    val: tuple[str, ...] = ()  # optional validation scenes
    synthetic: SynthSpec | None = None  # train on generated scenes instead of ``train``
    in_memory: bool = True  # load every scene once (small sets) instead of random access per step
    batch_size: int = 4  # scenes per device and step
    num_workers: int = 0  # DataLoader worker processes
    shuffle: bool = True  # reshuffle each epoch (the order is a function of seed and epoch)
    max_av_distance: float = 150.0  # metres; steps this far from the AV are invalid in training
    train_mask_radius: float = 100.0  # metres from the AV at the current step for non-role agents
    train_min_future: int = 5  # valid future steps a non-role agent needs to enter the loss
    train_max_num: int = 32  # at most this many loss agents per scene (role agents always stay)

    def __post_init__(self) -> None:
        _require(not (self.train and self.synthetic is not None),
                 f"train={list(self.train)}, synthetic={self.synthetic}: give only one of them")
        _require(self.batch_size >= 1, f"batch_size={self.batch_size}: need >= 1")
        _require(self.num_workers >= 0, f"num_workers={self.num_workers}: need >= 0")
        _require(self.max_av_distance > 0, f"max_av_distance={self.max_av_distance}: need > 0")
        _require(self.train_mask_radius > 0, f"train_mask_radius={self.train_mask_radius}: need > 0")
        _require(0 <= self.train_min_future <= 80, f"train_min_future={self.train_min_future}: need 0..80")
        _require(self.train_max_num >= 1, f"train_max_num={self.train_max_num}: need >= 1")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up, then a cosine decay to ``lr * min_lr_ratio`` at the last step."""

    lr: float = 5e-4  # peak learning rate
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    min_lr_ratio: float = 0.01  # floor of the cosine, as a fraction of lr
    grad_clip: float = 0.5  # global gradient norm; 0 disables clipping
    label_smoothing: float = 0.1

    def __post_init__(self) -> None:
        _require(0 < self.lr < 1, f"lr={self.lr}: need 0 < lr < 1")
        _require(self.weight_decay >= 0, f"weight_decay={self.weight_decay}: need >= 0")
        _require(all(0 <= b < 1 for b in self.betas), f"betas={self.betas}: each needs 0 <= beta < 1")
        _require(self.warmup_steps >= 0, f"warmup_steps={self.warmup_steps}: need >= 0")
        _require(0 <= self.min_lr_ratio <= 1, f"min_lr_ratio={self.min_lr_ratio}: need 0..1")
        _require(self.grad_clip >= 0, f"grad_clip={self.grad_clip}: need >= 0")
        _require(0 <= self.label_smoothing < 1, f"label_smoothing={self.label_smoothing}: need 0 <= x < 1")


@dataclass(frozen=True)
class TrainerConfig:
    """The Lightning loop: length, precision, devices, logging and checkpoint cadence."""

    max_steps: int = 1000  # optimizer steps; -1 = run for max_epochs
    max_epochs: int = -1  # -1 = bounded by max_steps only
    precision: Literal["fp32", "bf16"] = "fp32"  # bf16 = bf16-mixed autocast (CPU or GPU)
    accelerator: Literal["auto", "cpu", "gpu"] = "auto"
    devices: int = 1  # devices per node
    num_nodes: int = 1
    strategy: Literal["auto", "ddp"] = "auto"
    log_every: int = 10  # steps between logged metrics
    checkpoint_every: int = 500  # steps between checkpoints (last.ckpt is always kept)
    val_every: int = 0  # steps between validation passes; 0 = never
    seed: int = 0
    out_dir: str = "runs/pretrain"
    progress_bar: bool = True

    def __post_init__(self) -> None:
        _require(self.max_steps >= 1 or self.max_steps == -1, f"max_steps={self.max_steps}: need >= 1 or -1")
        _require(self.max_epochs >= 1 or self.max_epochs == -1,
                 f"max_epochs={self.max_epochs}: need >= 1 or -1")
        _require(self.max_steps != -1 or self.max_epochs != -1, "max_steps=-1 and max_epochs=-1: set one")
        _require(self.devices >= 1, f"devices={self.devices}: need >= 1")
        _require(self.num_nodes >= 1, f"num_nodes={self.num_nodes}: need >= 1")
        _require(self.log_every >= 1, f"log_every={self.log_every}: need >= 1")
        _require(self.checkpoint_every >= 1, f"checkpoint_every={self.checkpoint_every}: need >= 1")
        _require(self.val_every >= 0, f"val_every={self.val_every}: need >= 0")
        _require(bool(self.out_dir), "out_dir='': need a folder")


@dataclass(frozen=True)
class PretrainConfig:
    """Imitation (next-token prediction) pre-training, reference sections 3.5 and 4."""

    vocab: str = "default"  # MotionVocab file (``grbo tokens build``); "default" = the shipped one
    model: ModelConfig = field(default_factory=lambda: ModelConfig.preset("nano"))
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def __post_init__(self) -> None:
        _require(bool(self.vocab), "vocab='': give a vocabulary file (grbo tokens build) or 'default'")
        _require(bool(self.data.train) or self.data.synthetic is not None,
                 "data: no training scenes; set data.train (TFRecord paths) or data.synthetic")


# ---- generic loading ----------------------------------------------------------------------------


def load_config(cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Build ``cls`` from an optional YAML file plus dotted ``key=value`` overrides."""
    raw = load_yaml_tree(path) if path is not None else {}
    raw = apply_overrides(raw, overrides)
    where = str(path) if path is not None else "<defaults>"
    if overrides:
        where += " + overrides"
    return from_dict(cls, raw, where=where)


def load_yaml_tree(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a YAML mapping, resolving ``base:`` chains (relative to the including file)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    if path.resolve() in _seen:
        raise ConfigError(f"{path}: 'base' chain loops back onto itself")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: {BASE_KEY}={base!r}: must be a file path")
    return deep_merge(load_yaml_tree(path.parent / base, (*_seen, path.resolve())), data)


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``; nested mappings merge, everything else is replaced."""
    out = dict(base)
    for k, v in top.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` strings (value parsed as a YAML scalar/flow value) to a raw mapping."""
    out = dict(raw)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key or any(not p for p in key.split(".")):
            raise ConfigError(f"override {item!r}: expected dotted.key=value")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"override {item!r}: value is not valid YAML: {e}") from None
        parts = key.split(".")
        tree: dict[str, Any] = {parts[-1]: value}
        for p in reversed(parts[:-1]):
            tree = {p: tree}
        out = deep_merge(out, tree)
    return out


def from_dict(cls: type[T], data: Any, *, where: str, prefix: str = "", base: Any = None) -> T:
    """Build dataclass ``cls`` from a raw mapping, rejecting unknown keys and wrong types.

    Keys not given keep ``base``'s values (default: the field defaults); a nested dataclass field
    starts from its default instance, so a YAML section is a diff over it.
    """
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'config'}: expected a mapping, got {data!r}")
    data = dict(data)
    names = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    if PRESET_KEY in data and PRESET_KEY not in names and hasattr(cls, "preset"):
        name = data.pop(PRESET_KEY)
        try:
            base = cls.preset(name)  # type: ignore[attr-defined]
        except (KeyError, ValueError, ConfigError) as e:
            raise ConfigError(f"{where}: {prefix}{PRESET_KEY}={name!r}: {e}") from None
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown key {prefix}{unknown[0]} (known: {', '.join(sorted(names))})")
    kwargs = {}
    for k, v in data.items():
        start = getattr(base, k) if base is not None else _field_default(names[k])
        kwargs[k] = _coerce(hints[k], v, where=where, key=f"{prefix}{k}", base=start)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{where}: {prefix}{e}") from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {prefix.rstrip('.') or cls.__name__}: {e}") from None


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _coerce(tp: Any, value: Any, *, where: str, key: str, base: Any = None) -> Any:
    """Check/convert one raw value against a type annotation (``base``: the value it replaces)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    bad = ConfigError(f"{where}: {key}={value!r}: expected {_type_name(tp)}")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in (a for a in args if a is not type(None)):
            try:
                return _coerce(a, value, where=where, key=key, base=base)
            except ConfigError:
                if len(args) == 2:
                    raise
        raise bad
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where}: {key}={value!r}: expected one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        start = base if isinstance(base, tp) else None
        return from_dict(tp, value, where=where, prefix=f"{key}.", base=start)
    if origin is tuple:
        if isinstance(value, str) and args and args[0] is str:
            value = [value]
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where=where, key=f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: {key}={value!r}: expected {len(args)} values")
        return tuple(_coerce(a, v, where=where, key=f"{key}[{i}]")
                     for i, (a, v) in enumerate(zip(args, value)))
    if origin in (dict, Mapping) or tp in (dict, Any):
        return value
    return _scalar(tp, value, bad)


def _scalar(tp: Any, value: Any, bad: ConfigError) -> Any:
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise bad
    if tp is float:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" as a string
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, (int, float)) and math.isfinite(value):
            return float(value)
        raise bad
    if tp in (str, Path):
        if isinstance(value, (str, Path)):
            return str(value) if tp is str else Path(value)
        raise bad
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise bad


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


# ---- saving -------------------------------------------------------------------------------------


def to_dict(obj: Any) -> Any:
    """Plain YAML-able tree of a (nested) dataclass: tuples become lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dump_config(obj: Any) -> str:
    return yaml.safe_dump(to_dict(obj), sort_keys=False)


def save_config(obj: Any, path: str | Path) -> Path:
    """Write the resolved config as YAML (atomically)."""
    return atomic_write_text(path, dump_config(obj))
