"""The motion-token vocabulary: per agent type, K short box trajectories of 0.5 s.

A token is a 6-point trajectory (x, y, heading at 0, 0.1, ..., 0.5 s) in the frame of the agent at
token start (origin at the box centre, heading along +x), so point 0 is always (0, 0, 0). Rows of
the type axis are vehicle, pedestrian, cyclist (``token_type`` maps ``AgentKind`` onto them; OTHER
uses the vehicle row). ``contour`` holds the canonical box (``constants.CANONICAL_BOX``, not the real
agent size) placed at each of the 6 poses; matching and the model's token embedding use it.

Files are ``.npz`` holding ``traj`` (float32), ``box`` (canonical length/width per type) and a JSON
``meta`` string; the contour is rebuilt from them on load, so it always agrees with ``traj``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from grbo.constants import CANONICAL_BOX, NUM_TOKEN_TYPES, STEPS_PER_TOKEN, AgentKind
from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_bytes
from grbo.geometry import box_corners

FORMAT_VERSION = 1
DEFAULT_VOCAB_PATH = Path(__file__).with_name("default_vocab.npz")
NUM_TOKEN_POINTS = STEPS_PER_TOKEN + 1  # 6 poses per token, 0 .. 0.5 s


def canonical_box(device: torch.device | str | None = None) -> Tensor:
    """[3, 2] float32: canonical (length, width) in metres per vocabulary row."""
    sizes = [CANONICAL_BOX[i] for i in range(NUM_TOKEN_TYPES)]
    return torch.tensor(sizes, dtype=torch.float32, device=device)


def token_type(kind: Tensor) -> Tensor:
    """Vocabulary row of each agent. kind [...] int64 AgentKind -> [...] int64 in {0, 1, 2}."""
    kind = kind.long()
    outside = (kind < 0) | (kind >= NUM_TOKEN_TYPES)
    return torch.where(outside, torch.full_like(kind, int(AgentKind.VEHICLE)), kind)


def trajectory_contour(traj: Tensor, box: Tensor) -> Tensor:
    """Canonical box corners along token trajectories.

    traj [3, K, P, 3] (x, y, heading), box [3, 2] (length, width) -> [3, K, P, 4, 2], corners in the
    order left-front, right-front, right-back, left-back.
    """
    length = box[:, 0].view(-1, 1, 1)
    width = box[:, 1].view(-1, 1, 1)
    return box_corners(traj[..., :2], traj[..., 2], length, width)


@dataclass(frozen=True)
class MotionVocab:
    """Per-type motion-token vocabulary (see the module docstring for frames)."""

    traj: Tensor  # [3, K, 6, 3] float32: x, y (m), heading (rad) in the token-start frame
    contour: Tensor  # [3, K, 6, 4, 2] float32: canonical box corners at each pose
    meta: dict[str, Any] = field(default_factory=dict, compare=False)  # JSON-able build information
    box: Tensor | None = field(default=None, compare=False)  # [3, 2] (length, width); None = canonical

    def __post_init__(self) -> None:
        if self.box is None:
            object.__setattr__(self, "box", canonical_box(self.traj.device))

    # ---- construction ------------------------------------------------------------------
    @staticmethod
    def from_traj(traj: Tensor | np.ndarray, meta: dict[str, Any] | None = None,
                  box: Tensor | None = None) -> MotionVocab:
        """Vocabulary from token trajectories traj [3, K, 6, 3]; box [3, 2] defaults to the canonical
        boxes. Point 0 of every token is set to exactly (0, 0, 0)."""
        traj = torch.as_tensor(traj, dtype=torch.float32).clone()
        _check_traj(traj, "traj")
        traj[:, :, 0] = 0.0
        box = canonical_box(traj.device) if box is None else box.to(traj.device, torch.float32)
        meta = dict(meta or {})
        meta.setdefault("box", box.tolist())
        return MotionVocab(traj, trajectory_contour(traj, box), meta, box)

    # ---- properties ----------------------------------------------------------------------
    @property
    def size(self) -> int:
        """K, tokens per type."""
        return int(self.traj.shape[1])

    @property
    def device(self) -> torch.device:
        return self.traj.device

    @property
    def end_pose(self) -> Tensor:
        """[3, K, 3] the pose at 0.5 s of every token (token-start frame)."""
        return self.traj[:, :, -1]

    @property
    def end_contour(self) -> Tensor:
        """[3, K, 4, 2] box corners at 0.5 s of every token (what matching compares)."""
        return self.contour[:, :, -1]

    token_type = staticmethod(token_type)

    def to(self, device: torch.device | str) -> MotionVocab:
        if self.traj.device == torch.device(device):
            return self
        return replace(self, traj=self.traj.to(device), contour=self.contour.to(device),
                       box=self.box.to(device))

    # ---- files -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` atomically (traj, box, JSON meta)."""
        buf = io.BytesIO()
        np.savez_compressed(
            buf, traj=self.traj.detach().cpu().numpy().astype(np.float32),
            box=self.box.cpu().numpy(), meta=np.array(json.dumps(self.meta)),
            format_version=np.array(FORMAT_VERSION))
        return atomic_write_bytes(path, buf.getvalue())

    @staticmethod
    def load(path: str | Path, device: torch.device | str = "cpu") -> MotionVocab:
        """Read a file written by ``save``; raises ConfigError naming the file on a bad one."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"vocabulary file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # zip / format errors
            raise ConfigError(f"vocabulary file {path} is not a readable .npz: {e}") from e
        for key in ("traj", "box", "meta"):
            if key not in arrays:
                raise ConfigError(f"vocabulary file {path} lacks the array '{key}'")
        version = int(arrays.get("format_version", np.array(FORMAT_VERSION)))
        if version > FORMAT_VERSION:
            raise ConfigError(f"vocabulary file {path} has format_version {version}; this grbo reads <= "
                              f"{FORMAT_VERSION}")
        traj = torch.from_numpy(np.asarray(arrays["traj"], dtype=np.float32))
        _check_traj(traj, f"{path}: traj")
        box = torch.from_numpy(np.asarray(arrays["box"], dtype=np.float32))
        if tuple(box.shape) != (NUM_TOKEN_TYPES, 2) or not bool((box > 0).all()):
            raise ConfigError(f"vocabulary file {path}: box has shape {tuple(box.shape)} / values "
                              f"{box.tolist()}, expected [3, 2] positive lengths")
        meta = json.loads(str(arrays["meta"]))
        meta["box"] = box.tolist()
        return MotionVocab.from_traj(traj, meta, box).to(device)

    @staticmethod
    def default(device: torch.device | str = "cpu") -> MotionVocab:
        """The vocabulary shipped with grbo, built from synthetic scenes only
        (``scripts/build_default_vocab.py``)."""
        return MotionVocab.load(DEFAULT_VOCAB_PATH, device)

    def describe(self) -> str:
        """One line per type: size, tokens from data, displacement range."""
        disp = self.end_pose[..., :2].norm(dim=-1)
        rows = []
        n_data = self.meta.get("num_data_tokens", [self.size] * NUM_TOKEN_TYPES)
        for i, name in enumerate(("vehicle", "pedestrian", "cyclist")):
            rows.append(f"{name}: K={self.size} from_data={n_data[i]} "
                        f"end displacement {disp[i].min():.3f}..{disp[i].max():.2f} m")
        return "\n".join(rows)


def _check_traj(traj: Tensor, where: str) -> None:
    if traj.dim() != 4 or traj.shape[0] != NUM_TOKEN_TYPES or traj.shape[2] != NUM_TOKEN_POINTS \
            or traj.shape[3] != 3 or traj.shape[1] < 1:
        raise ConfigError(f"{where} has shape {tuple(traj.shape)}, expected [3, K, 6, 3]")
    if not bool(torch.isfinite(traj).all()):
        raise ConfigError(f"{where} holds NaN or inf")
