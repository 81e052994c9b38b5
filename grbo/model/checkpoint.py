"""Policy checkpoints: one file with the weights, the model config and the motion vocabulary.

Layout (a ``torch.save`` dict): ``format`` = "grbo-policy", ``version``, ``model_config``
(``ModelConfig.to_dict()``), ``vocab`` (``traj`` [3, K, 6, 3], ``box`` [3, 2], ``meta``),
``state_dict`` and ``extra`` (free-form: step, optimiser state, training config ...).
Written atomically, so a crash never leaves half a checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from grbo.errors import ConfigError
from grbo.fsutil import atomic_torch_save
from grbo.model.config import ModelConfig
from grbo.model.policy import SmartPolicy

FORMAT = "grbo-policy"
VERSION = 1


def save_checkpoint(path: str | Path, policy: SmartPolicy, vocab: Any = None,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``policy`` (weights + config) and its vocabulary (default ``policy.vocab``) to ``path``."""
    vocab = policy.vocab if vocab is None else vocab
    _check_vocab(policy.cfg, vocab, where="save_checkpoint")
    state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    box = getattr(vocab, "box", None)
    payload = {
        "format": FORMAT, "version": VERSION, "model_config": policy.cfg.to_dict(),
        "vocab": {"traj": vocab.traj.detach().cpu(), "box": None if box is None else box.detach().cpu(),
                  "meta": dict(getattr(vocab, "meta", {}) or {})},
        "state_dict": state, "extra": dict(extra or {}),
    }
    return atomic_torch_save(payload, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, checked for format; ConfigError names the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated or foreign file
        raise ConfigError(f"checkpoint {path} is not readable: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ConfigError(f"checkpoint {path} is not a grbo policy checkpoint (format "
                          f"{ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})")
    if int(ckpt.get("version", 0)) > VERSION:
        raise ConfigError(f"checkpoint {path} has version {ckpt['version']}; this grbo reads <= {VERSION}")
    for key in ("model_config", "vocab", "state_dict"):
        if key not in ckpt:
            raise ConfigError(f"checkpoint {path} lacks '{key}'")
    return ckpt


def load_policy(path: str | Path, device: torch.device | str = "cpu", *,
                vocab: Any = None) -> tuple[SmartPolicy, Any, dict[str, Any]]:
    """-> (policy in eval mode on ``device``, its MotionVocab, extra). If ``vocab`` is given it
    must equal the checkpoint's vocabulary (ConfigError otherwise)."""
    ckpt = load_checkpoint(path)
    cfg = ModelConfig.from_dict(ckpt["model_config"])
    stored = _vocab_from_dict(ckpt["vocab"])
    if vocab is not None:
        _check_same_vocab(stored, vocab, path)
    _check_vocab(cfg, stored, where=f"checkpoint {path}")
    policy = SmartPolicy(cfg, stored)
    own = policy.state_dict()
    for key, val in ckpt["state_dict"].items():
        if key in own and own[key].shape != val.shape:
            raise ConfigError(f"checkpoint {path}: weight {key} has shape {tuple(val.shape)}, the model "
                              f"config builds {tuple(own[key].shape)}")
    missing, unexpected = policy.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise ConfigError(f"checkpoint {path}: missing weights {missing[:5]}, unexpected {unexpected[:5]}")
    policy.vocab = stored.to(device)
    return policy.to(device).eval(), policy.vocab, dict(ckpt.get("extra", {}))


def _vocab_from_dict(d: dict[str, Any]) -> Any:
    from grbo.tokens.vocab import MotionVocab  # model sits above tokens

    return MotionVocab.from_traj(d["traj"], d.get("meta") or {}, d.get("box"))


def _check_vocab(cfg: ModelConfig, vocab: Any, where: str) -> None:
    k = int(vocab.traj.shape[1])
    if k != cfg.vocab_size:
        raise ConfigError(f"{where}: vocabulary has K={k} tokens but "
                          f"model_config.vocab_size={cfg.vocab_size}")


def _check_same_vocab(stored: Any, given: Any, path: str | Path) -> None:
    a, b = stored.traj.cpu(), given.traj.detach().cpu()
    if a.shape != b.shape:
        raise ConfigError(f"checkpoint {path} was trained with a vocabulary of shape {tuple(a.shape)}, "
                          f"the given vocabulary has {tuple(b.shape)}")
    if not torch.allclose(a, b, atol=1e-6):
        worst = float((a - b).abs().max())
        raise ConfigError(f"checkpoint {path} was trained with a different vocabulary (token "
                          f"trajectories differ by up to {worst:.3g})")
