"""The pipeline's report: the paper's tables (val, top-10% safety-critical, real scenes),
``summary.json``, training curves and before/after rollout GIFs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from grbo.evaluation.report import aggregate, markdown_table, select_top_fraction
from grbo.fsutil import atomic_write_json, atomic_write_text

SPLIT_TITLES = {"val": "Validation (synthetic, held out)",
                "safety_critical": "Top-10% safety-critical (selected under the imitation model)",
                "real": "Real WOMD scenes"}


def split_rows(evals: dict[tuple[str, str], list[dict[str, Any]]], fraction: float
               ) -> tuple[dict[tuple[str, str], list[dict[str, Any]]], list[str]]:
    """Add the safety-critical split: the imitation model's top ``fraction`` val scenes by collision
    rate; every method's rows on those scenes (per-scene seeds make this equal to re-evaluating)."""
    out = dict(evals)
    chosen = select_top_fraction(evals[("imitation", "val")], fraction)
    keep = set(chosen)
    for (m, split), rows in evals.items():
        if split == "val":
            out[(m, "safety_critical")] = [r for r in rows if r["scenario_id"] in keep]
    return out, chosen


def write_report(out: Path, profile: Any, ckpts: dict[str, str], evals: dict[tuple[str, str], list[dict[str, Any]]],
                 data: dict[str, Any], extra: dict[str, dict[Any, list[dict[str, Any]]]] | None = None
                 ) -> dict[str, Any]:
    """Tables, ``summary.json``, curves and GIFs of a pipeline run. ``extra``: per-scene val rows of
    the extra GRBO runs, ``{"beta": {beta: rows}, "seed": {seed: rows}}`` (``Profile.beta_sweep``,
    ``grbo_seeds``), tabled with the main GRBO row (and the beta sweep plotted)."""
    from grbo.experiments.pipeline import METHOD_ORDER, profile_dict

    evals, chosen = split_rows(evals, profile.safety_fraction)
    atomic_write_json(out / "safety_critical.json", {"scenario_ids": chosen, "fraction": profile.safety_fraction,
                                                     "selected_by": "imitation", "key": "collision_rate"})
    methods = [m for m in METHOD_ORDER if m in ckpts]
    rows, tables = [], []
    for split in ("val", "safety_critical", "real"):
        if ("imitation", split) not in evals:
            continue
        aggs = [(m, aggregate(evals[(m, split)])) for m in methods if (m, split) in evals]
        tables.append(markdown_table(aggs, baseline=aggs[0][1], title=SPLIT_TITLES[split]))
        for m, agg in aggs:
            rows.append({"method": m, "split": split, **{k: float(agg[k]) for k in
                         ("collision_rate", "realism_meta_metric", "kinematic", "interactive", "map_based")},
                         "scenes": int(agg["scenes"]), "rollouts": profile.rollouts, "seed": profile.eval_seed})
    summary = {"rows": rows, "config": profile_dict(profile), "checkpoints": ckpts, "data": data}
    figures = []
    extra = extra or {}
    if ("grbo", "val") in evals and extra.get("beta"):
        points = variant_points(evals, extra["beta"], _main_value(profile, "beta"), "beta")
        summary["beta_sweep"] = points
        tables.append(variant_table(points, aggregate(evals[("imitation", "val")]), "beta",
                                    "Beta sweep (GRBO from the imitation model, validation)"))
        figures.append(_beta_figure(out, points))
    if ("grbo", "val") in evals and extra.get("seed"):
        points = variant_points(evals, extra["seed"], _main_value(profile, "seed"), "seed")
        summary["grbo_seeds"] = points
        tables.append(variant_table(points, aggregate(evals[("imitation", "val")]), "seed",
                                    "GRBO over training seeds (validation)", spread=True))
    atomic_write_json(out / "summary.json", summary)
    header = (f"# grbo {profile.name} reproduction\n\nWOSAC 2025 metrics, {profile.rollouts} rollouts per scene, "
              f"top-k {profile.eval_k}, evaluation seed {profile.eval_seed}. Relative change against the "
              f"imitation row in brackets.\n\n")
    atomic_write_text(out / "tables.md", header + "\n".join(tables))
    figures = _curves(out, ckpts) + figures
    gifs = _gifs(out, profile, ckpts, data, chosen)
    return {"tables": str(out / "tables.md"), "summary": str(out / "summary.json"),
            "figures": [str(f) for f in figures], "gifs": [str(g) for g in gifs]}


def _main_value(profile: Any, key: str) -> float:
    """``beta`` or ``seed`` of the main GRBO run: its config with the profile's overrides."""
    from grbo.experiments.pipeline import _config_path
    from grbo.train.config import load_config
    from grbo.train.posttrain_config import PosttrainConfig

    cfg = load_config(PosttrainConfig, _config_path("configs/experiment/pipeline_grbo.yaml"),
                      list(profile.posttrain_overrides.get("grbo", ())))
    return float(getattr(cfg, key))


def variant_points(evals: dict[tuple[str, str], list[dict[str, Any]]], runs: dict[Any, list[dict[str, Any]]],
                   main: float, key: str) -> list[dict[str, Any]]:
    """One point per value of ``key`` (the main GRBO run at ``main`` plus the extra runs), sorted:
    the value, val collision rate, realism meta-metric and its parts, scenes, ``default``."""
    rows = {main: evals[("grbo", "val")], **{float(v): r for v, r in runs.items()}}
    keys = ("collision_rate", "realism_meta_metric", "kinematic", "interactive", "map_based")
    points = []
    for v in sorted(rows):
        agg = aggregate(rows[v])
        points.append({key: v if key == "beta" else int(v), **{k: float(agg[k]) for k in keys},
                       "scenes": int(agg["scenes"]), "default": v == main})
    return points


def variant_table(points: list[dict[str, Any]], baseline: dict[str, float], key: str, title: str,
                  spread: bool = False) -> str:
    """Markdown table of extra GRBO runs, relative changes against the imitation model; ``spread``
    adds a mean +- std row (sample std over the runs)."""
    cols = ("collision_rate", "realism_meta_metric", "interactive", "map_based", "kinematic")

    def rel(v: float, k: str) -> str:
        return f"{100.0 * (v - baseline[k]) / baseline[k]:+.1f}%" if baseline.get(k) else "n/a"

    lines = [f"### {title}", "",
             f"| {key} | Collision rate | Realism meta-metric | Interactive | Map-based | Kinematic |",
             "|---|---|---|---|---|---|"]
    for p in points:
        cells = [f"{p[key]:g}" + (" (default)" if p["default"] else "")]
        cells += [f"{p[k]:.4f} ({rel(p[k], k)})" for k in cols]
        lines.append("| " + " | ".join(cells) + " |")
    if spread and len(points) > 1:
        cells = [f"mean +- std ({len(points)} runs)"]
        for k in cols:
            vals = [p[k] for p in points]
            mean = sum(vals) / len(vals)
            std = (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5
            cells.append(f"{mean:.4f} +- {std:.4f} ({rel(mean, k)})")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"{points[0]['scenes']} scenes; relative change against the imitation model"]
    return "\n".join(lines) + "\n"


def _beta_figure(out: Path, points: list[dict[str, Any]]) -> Path:
    from grbo.viz.curves import beta_sweep_figure, save_figure

    pts = [{"beta": p["beta"], "collision": p["collision_rate"], "realism": p["realism_meta_metric"],
            "name": f"beta={p['beta']:g}"} for p in points]
    return save_figure(beta_sweep_figure(pts, evaluated=True), out / "curves" / "beta_sweep.png")


def _curves(out: Path, ckpts: dict[str, str]) -> list[Path]:
    from grbo.viz.curves import plot_runs

    runs = [out / "runs" / m.replace("+", "_") for m in ckpts if m != "imitation"]
    runs = [r for r in runs if r.exists()]
    return plot_runs(runs, out / "curves") if runs else []


def _gifs(out: Path, profile: Any, ckpts: dict[str, str], data: dict[str, Any], chosen: list[str]) -> list[Path]:
    """Side-by-side GIF (log | imitation | GRBO) of the same rollout seed on the most
    collision-prone validation scenes."""
    import torch

    from grbo.data.dataset import load_scenarios
    from grbo.evaluation.openloop import scene_seed
    from grbo.model.checkpoint import load_policy
    from grbo.sim.rollout import RolloutEngine
    from grbo.viz.video import render_animation

    after = "grbo" if "grbo" in ckpts else next((m for m in ckpts if m != "imitation"), None)
    if after is None:
        return []
    scenes = {s.scenario_id[0]: s for s in load_scenarios(data["val"])}
    policies = {m: load_policy(ckpts[m])[0].eval() for m in ("imitation", after)}
    paths = []
    for sid in chosen[: profile.gif_scenes]:
        scn, trajs = scenes[sid], []
        for m in ("imitation", after):
            gen = torch.Generator().manual_seed(scene_seed(profile.eval_seed, sid))
            with torch.no_grad():
                ro = RolloutEngine().rollout(policies[m], scn, "top_k", 1, gen=gen, k=profile.eval_k, temperature=1.0)
            trajs.append(ro.traj[0])
        path = out / "rollouts" / f"{sid}__imitation_vs_{after.replace('+', '_')}.gif"
        path.parent.mkdir(parents=True, exist_ok=True)
        render_animation(scn, path, traj=[None, *trajs], titles=["log", "imitation", after])
        paths.append(path)
    return paths
