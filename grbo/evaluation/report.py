"""Evaluation tables in the paper's form: aggregate per-scene metrics, relative change vs a
baseline, write JSON / CSV / markdown. Pure functions over plain dicts (no model, no torch)."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grbo.errors import GrboError
from grbo.fsutil import atomic_write_json, atomic_write_text

# (key in the metrics dict, column title, higher is better)
PAPER_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("collision_rate", "Collision rate", False),
    ("realism_meta_metric", "Realism meta-metric", True),
    ("interactive", "Interactive", True),
    ("map_based", "Map-based", True),
    ("kinematic", "Kinematic", True),
)
EXTRA_COLUMNS: tuple[str, ...] = ("offroad_rate", "traffic_light_violation_rate", "min_ade")


def aggregate(per_scene: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Dataset-level metrics: the mean over scenes of every numeric field (the official WOSAC
    aggregation averages scene metrics), plus ``scenes``."""
    if not per_scene:
        raise GrboError("aggregate: no scenes were evaluated")
    keys = [k for k, v in per_scene[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    out: dict[str, float] = {}
    for k in keys:
        vals = [float(s[k]) for s in per_scene if isinstance(s.get(k), (int, float)) and math.isfinite(float(s[k]))]
        if vals:
            out[k] = sum(vals) / len(vals)
    out["scenes"] = len(per_scene)
    return out


def relative_change(value: float, baseline: float) -> float | None:
    """(value - baseline) / |baseline|, None when the baseline is 0."""
    if baseline == 0 or not math.isfinite(baseline):
        return None
    return (value - baseline) / abs(baseline)


def load_results(path: str | Path) -> dict[str, Any]:
    """Read an evaluation result (a run dir with ``metrics.json``, or the JSON file itself)."""
    p = Path(path)
    if p.is_dir():
        p = p / "metrics.json"
    if not p.exists():
        raise GrboError(f"baseline results not found: {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise GrboError(f"{p}: not a JSON evaluation result ({e})") from e
    if "aggregate" not in data:
        raise GrboError(f"{p}: has no 'aggregate' field; is it written by `grbo evaluate`?")
    return data


def _fmt(v: float | None, pct: bool = False) -> str:
    if v is None:
        return "—"
    return f"{v * 100:+.1f}%" if pct else f"{v:.4f}"


def markdown_table(rows: Sequence[tuple[str, dict[str, float]]], baseline: dict[str, float] | None = None,
                   title: str | None = None) -> str:
    """Rows of (name, aggregate metrics) -> markdown; with a baseline, each cell also shows the
    relative change against it, as the paper's tables do."""
    head = ["Method"] + [t for _, t, _ in PAPER_COLUMNS]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, agg in rows:
        cells = [name]
        for key, _, _ in PAPER_COLUMNS:
            v = agg.get(key)
            cell = _fmt(v)
            if baseline is not None and v is not None and key in baseline:
                cell += f" ({_fmt(relative_change(v, baseline[key]), pct=True)})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    n = rows[0][1].get("scenes") if rows else None
    if n is not None:
        lines += ["", f"{int(n)} scenes; relative change in brackets is against the first row"
                  if baseline is not None else f"{int(n)} scenes"]
    return "\n".join(lines) + "\n"


def per_scene_csv(per_scene: Sequence[dict[str, Any]]) -> str:
    keys: list[str] = []
    for s in per_scene:
        for k in s:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for s in per_scene:
        w.writerow(s)
    return buf.getvalue()


def write_results(out_dir: str | Path, per_scene: Sequence[dict[str, Any]], meta: dict[str, Any],
                  baseline: dict[str, Any] | None = None, name: str = "model") -> dict[str, Any]:
    """Write ``metrics.json`` (aggregate + per scene + meta), ``per_scene.csv``, ``table.md``."""
    out = Path(out_dir)
    agg = aggregate(per_scene)
    result = {"aggregate": agg, "per_scene": list(per_scene), "meta": meta}
    if baseline is not None:
        b = baseline["aggregate"]
        result["relative_to_baseline"] = {k: relative_change(agg[k], b[k]) for k, _, _ in PAPER_COLUMNS
                                          if k in agg and k in b}
    atomic_write_json(out / "metrics.json", result)
    atomic_write_text(out / "per_scene.csv", per_scene_csv(per_scene))
    rows = [(name, agg)]
    if baseline is not None:
        rows = [(baseline.get("meta", {}).get("name", "baseline"), baseline["aggregate"]), (name, agg)]
    table = markdown_table(rows, baseline["aggregate"] if baseline is not None else None)
    atomic_write_text(out / "table.md", table)
    return result


def select_top_fraction(per_scene: Sequence[dict[str, Any]], fraction: float,
                        key: str = "collision_rate") -> list[str]:
    """Scene ids of the top ``fraction`` of scenes by ``key`` (the paper's top-10% safety-critical
    split uses the imitation model's collision likelihood). At least one scene; ties by id."""
    if not 0 < fraction <= 1:
        raise GrboError(f"--select-safety-critical {fraction}: must be in (0, 1]")
    ranked = sorted(per_scene, key=lambda s: (-float(s[key]), str(s["scenario_id"])))
    n = max(1, round(fraction * len(ranked)))
    return [str(s["scenario_id"]) for s in ranked[:n]]
