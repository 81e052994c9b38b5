"""Training curves of post-training runs and the beta trade-off plot.

A post-training run directory holds ``metrics.csv`` (one row per logged optimiser step; columns
``step``, ``iteration``, ``epoch`` and namespaced quantities such as ``rollout/collision_rate``),
``config.yaml`` (the resolved config) and, once evaluated, an evaluation JSON with
``collision_rate`` and ``realism_meta_metric`` (searched under ``eval*/`` and the run directory).
Functions here return matplotlib figures; ``save_figure`` writes them atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from grbo.errors import DataError  # noqa: E402
from grbo.fsutil import atomic_write_bytes  # noqa: E402

INDEX_COLUMNS = ("step", "iteration", "epoch", "wall_time")


@dataclass(frozen=True)
class RunLog:
    """The logged curves of one run: column name -> list of floats (nan where missing)."""

    name: str
    path: Path
    columns: dict[str, list[float]]
    config: dict[str, Any]

    @property
    def steps(self) -> list[float]:
        return self.columns.get("step", list(range(len(next(iter(self.columns.values()), [])))))


def _float(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def read_run(run_dir: str | Path) -> RunLog:
    """Read ``metrics.csv`` (and ``config.yaml`` when present) of a run directory."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.csv" if run_dir.is_dir() else run_dir
    if not path.is_file():
        raise DataError(f"{run_dir}: no metrics.csv (is this a post-training run directory?)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise DataError(f"{path}: metrics.csv has a header but no rows yet")
    names = list(rows[0].keys())
    columns = {n: [_float(r.get(n, "")) for r in rows] for n in names}
    config: dict[str, Any] = {}
    cfg_path = path.parent / "config.yaml"
    if cfg_path.is_file():
        import yaml

        config = yaml.safe_load(cfg_path.read_text()) or {}
    return RunLog(name=path.parent.name, path=path.parent, columns=columns, config=config)


def metric_names(runs: list[RunLog]) -> list[str]:
    """Every plotted quantity over all runs (index columns excluded), in first-seen order."""
    seen: dict[str, None] = {}
    for run in runs:
        for n in run.columns:
            if n not in INDEX_COLUMNS and any(not math.isnan(v) for v in run.columns[n]):
                seen.setdefault(n, None)
    return list(seen)


def curve_figure(runs: list[RunLog], metric: str, smooth: int = 1) -> Figure:
    """One quantity against the optimiser step, a line per run (moving average over ``smooth``)."""
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    for run in runs:
        ys = run.columns.get(metric)
        if ys is None:
            continue
        ax.plot(run.steps, _moving_average(ys, smooth), label=run.name, lw=1.4)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(metric)
    ax.set_title(metric)
    ax.grid(alpha=0.3)
    if len(runs) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def overview_figure(runs: list[RunLog], metrics: list[str], smooth: int = 1) -> Figure:
    """All quantities in one grid (3 columns)."""
    cols = 3
    rows = max(1, math.ceil(len(metrics) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), dpi=90, squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        for run in runs:
            if metric in run.columns:
                ax.plot(run.steps, _moving_average(run.columns[metric], smooth), label=run.name, lw=1.1)
        ax.set_title(metric, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    if len(runs) > 1:
        axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def _moving_average(ys: list[float], window: int) -> list[float]:
    if window <= 1:
        return ys
    out, acc = [], []
    for y in ys:
        acc.append(y)
        acc = acc[-window:]
        vals = [v for v in acc if not math.isnan(v)]
        out.append(sum(vals) / len(vals) if vals else math.nan)
    return out


def find_eval_result(run_dir: Path) -> dict[str, float] | None:
    """The first JSON under ``run_dir`` (eval*/ first) with ``collision_rate`` and
    ``realism_meta_metric`` at its top level or under ``aggregate``/``metrics``; None if absent."""
    candidates = sorted(run_dir.glob("eval*/**/*.json")) + sorted(run_dir.glob("eval*.json"))
    for path in candidates:
        try:
            obj = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        for d in (obj, obj.get("aggregate") if isinstance(obj, dict) else None,
                  obj.get("metrics") if isinstance(obj, dict) else None):
            if isinstance(d, dict) and "collision_rate" in d and "realism_meta_metric" in d:
                return {"collision_rate": float(d["collision_rate"]),
                        "realism_meta_metric": float(d["realism_meta_metric"]), "source": str(path)}
    return None


def _last(run: RunLog, name: str, tail: int = 5) -> float:
    vals = [v for v in run.columns.get(name, []) if not math.isnan(v)][-tail:]
    return sum(vals) / len(vals) if vals else math.nan


def beta_sweep_points(runs: list[RunLog]) -> tuple[list[dict[str, float]], bool]:
    """(points, evaluated): one point per GRBO run (``method: grbo`` in its config) with its beta,
    collision and realism; other methods are left out (their beta means nothing).

    With evaluation results for every such run, collision = evaluated collision rate and realism =
    realism meta-metric; otherwise training proxies: the mean of the last 5 logged rollout
    collision rates and the KL to the reference (lower KL = closer to the imitation model).
    """
    runs = [r for r in runs if r.config.get("method") == "grbo"]
    evals = [find_eval_result(r.path) for r in runs]
    evaluated = all(e is not None for e in evals) and bool(runs)
    points = []
    for run, ev in zip(runs, evals):
        beta = float(run.config.get("beta", math.nan))
        if evaluated:
            points.append({"beta": beta, "collision": ev["collision_rate"],
                           "realism": ev["realism_meta_metric"], "name": run.name})
        else:
            points.append({"beta": beta, "collision": _last(run, "rollout/collision_rate"),
                           "realism": _last(run, "train/kl"), "name": run.name})
    return points, evaluated


def beta_sweep_figure(points: list[dict[str, Any]], evaluated: bool) -> Figure:
    """Collision vs realism, one labelled point per run ({"beta", "collision", "realism", "name"});
    the points are joined in order of beta when every beta is different (a sweep)."""
    points = sorted(points, key=lambda p: (math.isnan(p["beta"]), p["beta"]))
    fig, ax = plt.subplots(figsize=(5.2, 4), dpi=110)
    xs = [p["realism"] for p in points]
    ys = [p["collision"] for p in points]
    distinct = len({p["beta"] for p in points}) == len(points)
    ax.plot(xs, ys, "-o" if distinct else "o", color="tab:blue", alpha=0.8)
    for p in points:
        label = f"beta={p['beta']:g}" if distinct else f"{p['name']} (beta={p['beta']:g})"
        ax.annotate(label, (p["realism"], p["collision"]), textcoords="offset points", xytext=(5, 4),
                    fontsize=8)
    if evaluated:
        ax.set_xlabel("realism meta-metric (higher is better)")
        ax.set_ylabel("collision rate (evaluation)")
    else:
        ax.set_xlabel("KL to reference (training; lower = closer to imitation)")
        ax.set_ylabel("rollout collision rate (training, last 5 steps)")
    ax.set_title("beta trade-off: collisions vs realism")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write a figure as PNG atomically and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_runs(run_dirs: list[str | Path], out_dir: str | Path, smooth: int = 1) -> list[Path]:
    """Every curve PNG (``<metric>.png``, ``overview.png``) and, for GRBO runs with 2+ different
    betas, ``beta_sweep.png``."""
    runs = [read_run(d) for d in run_dirs]
    out = Path(out_dir)
    metrics = metric_names(runs)
    written = [save_figure(curve_figure(runs, m, smooth), out / f"{m.replace('/', '_')}.png")
               for m in metrics]
    written.append(save_figure(overview_figure(runs, metrics, smooth), out / "overview.png"))
    points, evaluated = beta_sweep_points(runs)
    if len({p["beta"] for p in points}) > 1:
        written.append(save_figure(beta_sweep_figure(points, evaluated), out / "beta_sweep.png"))
    return written
