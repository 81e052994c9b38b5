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
                 data: dict[str, Any]) -> dict[str, Any]:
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
    atomic_write_json(out / "summary.json", summary)
    header = (f"# grbo {profile.name} reproduction\n\nWOSAC 2025 metrics, {profile.rollouts} rollouts per scene, "
              f"top-k {profile.eval_k}, evaluation seed {profile.eval_seed}. Relative change against the "
              f"imitation row in brackets.\n\n")
    atomic_write_text(out / "tables.md", header + "\n".join(tables))
    figures = _curves(out, ckpts)
    gifs = _gifs(out, profile, ckpts, data, chosen)
    return {"tables": str(out / "tables.md"), "summary": str(out / "summary.json"),
            "figures": [str(f) for f in figures], "gifs": [str(g) for g in gifs]}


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
