"""Logging and checkpoint state of post-training runs: a CSV + TensorBoard logger whose rows are
kept in memory (so a checkpoint carries the exact logged sequence and a resumed run continues it),
and the deterministic scene subset / iteration schedule.

Run directory layout (``grbo posttrain --out DIR``)::

    DIR/config.yaml            resolved PosttrainConfig (every field)
    DIR/subset.txt             the scenario ids of the deterministic training subset, one a line
    DIR/metrics.csv            one row per optimiser step (rewritten atomically)
    DIR/tb/                    TensorBoard event files (same quantities)
    DIR/checkpoints/last.pt    trainer state for --resume (policy, optimiser, schedule, rows)
    DIR/final.ckpt             the post-trained policy (grbo.model.checkpoint format)
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_text

# Columns that depend on wall-clock time (excluded when runs are compared for determinism).
TIMING_PREFIXES = ("time/", "rollout/steps_per_s", "rollout/agent_steps_per_s", "wall_time")


class MetricsLogger:
    """Rows of scalars -> ``metrics.csv`` (atomic rewrite) and TensorBoard under ``tb/``."""

    def __init__(self, run_dir: Path, rows: list[dict[str, float]] | None = None, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.rows: list[dict[str, float]] = list(rows or [])
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = int(self.rows[-1]["step"]) + 1 if self.rows else None
            self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=purge)
        if self.rows or not (self.run_dir / "metrics.csv").exists():
            self._write_csv()

    def log(self, row: dict[str, float]) -> None:
        self.rows.append(dict(row))
        if self._tb is not None:
            step = int(row["step"])
            for k, v in row.items():
                if k not in ("step",) and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(k, v, step)
            self._tb.flush()
        self._write_csv()

    def _write_csv(self) -> None:
        names: dict[str, None] = {}
        for r in self.rows:
            for k in r:
                names.setdefault(k, None)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(names) or ["step"], restval="")
        w.writeheader()
        for r in self.rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})
        atomic_write_text(self.run_dir / "metrics.csv", buf.getvalue())

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def _fmt(v: float) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def choose_subset(scenario_ids: list[str], share: float, seed: int) -> list[int]:
    """Indices of a deterministic ``share`` of the scenes (at least one), in file order.

    The choice depends only on the sorted scenario ids, ``share`` and ``seed``, so the same data in
    another order gives the same scenes.
    """
    n = len(scenario_ids)
    if n == 0:
        raise ConfigError("post-training got no training scenes")
    k = max(1, int(round(share * n)))
    order = sorted(range(n), key=lambda i: scenario_ids[i])
    rng = np.random.default_rng(seed)
    chosen = {order[int(j)] for j in rng.choice(n, size=k, replace=False)}
    return sorted(chosen)


def write_subset(path: Path, ids: list[str]) -> None:
    atomic_write_text(path, "".join(f"{i}\n" for i in ids))


def check_subset(path: Path, ids: list[str]) -> None:
    """On resume: the saved subset must equal the recomputed one."""
    saved = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if saved != list(ids):
        raise ConfigError(f"{path}: the saved training subset ({len(saved)} scenes) differs from the one "
                          f"this data and config give ({len(ids)} scenes); resume with the same data "
                          "and config")


def iteration_scenes(iteration: int, n_scenes: int, batch: int, seed: int) -> tuple[int, list[int]]:
    """(epoch, subset positions) of a global iteration: each epoch is a seeded permutation of the
    subset cut into batches of ``batch`` scenes (the last one may be smaller)."""
    per_epoch = -(-n_scenes // batch)
    epoch, k = divmod(iteration, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n_scenes)
    return epoch, [int(i) for i in perm[k * batch:(k + 1) * batch]]


def iterations_per_epoch(n_scenes: int, batch: int) -> int:
    return -(-n_scenes // batch)
