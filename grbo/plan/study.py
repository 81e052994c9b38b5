"""The closed-loop study: Top-K vs hybrid Warm-K/Top-K (and variants) on selected scenes and
seeds, written as per-scene metrics (JSON, CSV), a summary (``summary.json``), a markdown table
in the paper's form and side-by-side GIFs of two strategies on the same scene.

A strategy string is a base (``topk``, ``warmk``, ``hybrid``) with optional options beyond the
paper: ``+global`` (multi-agent Best-of-N score) and ``+adaptive`` (T_w from plan agreement),
e.g. ``hybrid+adaptive``. All strategies draw the same number of candidates per step.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from grbo.constants import AUTO_TABLE, is_edge_table_size
from grbo.data.scenario import Scenario
from grbo.errors import ConfigError
from grbo.fsutil import atomic_write_json, atomic_write_text
from grbo.metrics.closed_loop import SceneMetrics, aggregate, paired_differences
from grbo.plan.cost import SimStepCost, episode_metrics
from grbo.plan.planner import ClosedLoopPlanner, PlannerConfig, PlanResult
from grbo.plan.scenes import classify_scene
from grbo.plan.source import EngineSource
from grbo.sampling.best_of_n import BestOfNConfig
from grbo.sim.rollout import RolloutEngine

BASES = ("topk", "warmk", "hybrid")
OPTIONS = ("global", "adaptive")
LABELS = {"topk": "Top-K", "warmk": "Warm-K", "hybrid": "Hybrid Warm-K/Top-K"}


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs (defaults: the paper's comparison at CPU scale)."""

    strategies: tuple[str, ...] = ("topk", "hybrid")
    seeds: tuple[int, ...] = (0, 1, 2)
    bon: BestOfNConfig = field(default_factory=BestOfNConfig)
    others: str = "policy"  # "policy" (reactive sim agents) or "log" (log replay)
    num_replans: int = 16
    temperature: float = 1.0
    crop_radius: float | None = None  # keep only agents that come this close (m) to the logged SDC
    edge_table_size: int = AUTO_TABLE  # candidate rollouts' edge embeddings (RolloutEngine): auto, 0 exact, N
    gif_scenes: int = 2  # scenes with a side-by-side GIF of the first two strategies
    gif_stride: int = 2  # draw every n-th 10 Hz step

    def __post_init__(self) -> None:
        for s in self.strategies:
            parse_strategy(s)
        if not self.seeds:
            raise ConfigError("StudyConfig.seeds: need at least one seed")
        if not is_edge_table_size(self.edge_table_size):
            raise ConfigError(f"StudyConfig.edge_table_size={self.edge_table_size}: {AUTO_TABLE} (auto), 0 (exact) "
                              "or >= 2 points")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def parse_strategy(name: str) -> tuple[str, dict[str, Any]]:
    """``"hybrid+global+adaptive"`` -> (``"hybrid"``, BestOfNConfig overrides)."""
    base, *opts = name.split("+")
    if base not in BASES or any(o not in OPTIONS for o in opts):
        raise ConfigError(f"strategy {name!r}: base one of {BASES}, options from {OPTIONS} joined by '+'")
    over: dict[str, Any] = {}
    if "global" in opts:
        over["score"] = "global"
    if "adaptive" in opts:
        over["adaptive_t_warm"] = True
    return base, over


def crop_agents(scn: Scenario, radius: float) -> Scenario:
    """Keep the agents of a B = 1 scene that come within ``radius`` metres of the SDC's logged
    position at the same step (indices 10..90), and the SDC: a CPU-scale knob that removes agents
    which cannot interact with the ego within 8 s."""
    a = scn.agents
    e = int(scn.sdc_index[0])
    fut = slice(10, None)
    both = a.valid[0, :, fut] & a.valid[0, e : e + 1, fut]
    dist = torch.linalg.norm(a.xy[0, :, fut] - a.xy[0, e : e + 1, fut], dim=-1)
    near = (torch.where(both, dist, torch.full_like(dist, float("inf"))).amin(-1) <= radius) & a.mask[0]
    near[e] = True
    idx = near.nonzero()[:, 0]
    agents = dataclasses.replace(a, **{f.name: getattr(a, f.name)[:, idx] for f in dataclasses.fields(a)})
    return dataclasses.replace(scn, agents=agents)


def planner_for(policy: Any, strategy: str, cfg: StudyConfig) -> ClosedLoopPlanner:
    """The closed-loop planner of one strategy over ``policy`` (shared engine, one source)."""
    base, over = parse_strategy(strategy)
    bon = dataclasses.replace(cfg.bon, **over)
    if bon.adaptive_t_warm and base != "hybrid":
        raise ConfigError(f"strategy {strategy!r}: +adaptive needs the hybrid set "
                          "(it compares Top-K samples)")
    pcfg = PlannerConfig(strategy=base, bon=bon, others=cfg.others, num_replans=cfg.num_replans)  # type: ignore[arg-type]
    engine = RolloutEngine(edge_table_size=cfg.edge_table_size)
    source = EngineSource(policy, k=bon.k, temperature=cfg.temperature, engine=engine)
    return ClosedLoopPlanner(source, SimStepCost(all_agents=bon.score == "global"), pcfg)


def run_scenes(policy: Any, scenes: Sequence[tuple[Scenario, str]], cfg: StudyConfig, *,
               log: Callable[[str], None] = print, keep: int = 0) -> tuple[list[SceneMetrics], dict]:
    """Plan every (scene, scene_type) with every strategy and seed.

    Returns the per-episode metrics and, for the first ``keep`` scenes, the executed world
    trajectories ``{scenario_id: {strategy: [A, 91, 3]}}`` of seed ``cfg.seeds[0]`` (for GIFs).
    """
    planners = {s: planner_for(policy, s, cfg) for s in cfg.strategies}
    rows: list[SceneMetrics] = []
    kept: dict[str, dict[str, torch.Tensor]] = {}
    for i, (scn, scene_type) in enumerate(scenes):
        sid = scn.scenario_id[0]
        for strategy, planner in planners.items():
            for seed in cfg.seeds:
                t0 = time.perf_counter()
                res = planner.run(scn, seed=seed)
                m = episode_metrics(scn, res, strategy=strategy, scene_type=scene_type, seed=seed)
                rows.append(m)
                log(f"plan/ scene {i + 1}/{len(scenes)} {sid} ({scene_type}) {strategy} seed {seed}: "
                    f"progress {m.progress:.3f} accel {m.accel:.2f} collision {int(m.collision)} "
                    f"consistency {m.consistency:.2f} m ({time.perf_counter() - t0:.1f} s)")
                if i < keep and seed == cfg.seeds[0]:
                    kept.setdefault(sid, {})[strategy] = _world_traj(res)
    return rows, kept


def _world_traj(res: PlanResult) -> torch.Tensor:
    return torch.cat([res.xyz[..., :2], res.heading[..., None]], -1).cpu()  # [A, 91, 3]


def select_for_study(scenes: Iterable[Scenario], types: tuple[str, ...] = ("straight", "right_turn"),
                     max_per_type: int | None = None,
                     unprotected_only: bool = True) -> list[tuple[Scenario, str]]:
    """Classify scenes (``grbo.plan.scenes``) and keep unprotected ones of the wanted types."""
    out: list[tuple[Scenario, str]] = []
    count = {t: 0 for t in types}
    for batch in scenes:
        for b in range(batch.num_scenes):
            scn = batch.scene(b) if batch.num_scenes > 1 else batch
            info = classify_scene(scn)
            if info.scene_type in count and (info.unprotected or not unprotected_only):
                if max_per_type is None or count[info.scene_type] < max_per_type:
                    out.append((scn, info.scene_type))
                    count[info.scene_type] += 1
    return out


def summary_rows(rows: Sequence[SceneMetrics]) -> list[dict]:
    """``aggregate`` rows in the summary.json schema (plus off-road, consistency std, timing)."""
    keys = ("strategy", "scene_type", "progress_mean", "progress_std", "accel_mean", "accel_std",
            "collision_rate", "consistency_mean", "scenes", "seeds", "offroad_rate", "consistency_std",
            "replan_s", "warm_chosen_share", "n")
    return [{k: _clean(r[k]) for k in keys} for r in aggregate(rows)]


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def markdown_table(summary: Sequence[dict], baseline: str = "topk") -> str:
    """The paper's table: per scene type, each strategy's progress, acceleration, collisions
    (mean +- std over scenes and seeds), consistency, the change against ``baseline``, then
    off-road and how often the chosen plan was a Warm-K rollout (when the rows have them)."""
    lines = ["| scene | strategy | progress (%) | mean abs. accel. (m/s^2) | collision (%) | "
             "plan consistency (m) | vs Top-K: progress | vs Top-K: accel. | off-road (%) | Warm-K chosen (%) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for st in sorted({r["scene_type"] for r in summary}):
        group = [r for r in summary if r["scene_type"] == st]
        base = next((r for r in group if r["strategy"] == baseline), None)
        for r in group:
            rel_p = rel_a = ""
            if base is not None and r is not base and base["progress_mean"] and base["accel_mean"]:
                rel_p = f"{100 * (r['progress_mean'] / base['progress_mean'] - 1):+.1f}%"
                rel_a = f"{100 * (r['accel_mean'] / base['accel_mean'] - 1):+.1f}%"
            kind, *opts = r["strategy"].split("+")
            name = "+".join([LABELS.get(kind, kind), *opts])
            lines.append(
                f"| {st} ({r['scenes']} scenes x {r['seeds']} seeds) | {name} | "
                f"{100 * r['progress_mean']:.1f} ± {100 * r['progress_std']:.1f} | "
                f"{r['accel_mean']:.2f} ± {r['accel_std']:.2f} | {100 * r['collision_rate']:.1f} | "
                f"{_fmt(r['consistency_mean'])} | {rel_p} | {rel_a} | {_pct(r.get('offroad_rate'))} | "
                f"{_pct(r.get('warm_chosen_share'))} |")
    return "\n".join(lines) + "\n"


def paired_table(paired: Sequence[dict]) -> str:
    """Per-episode differences against Top-K (``paired_differences``): mean +- standard error."""
    lines = ["Paired against Top-K on the same scenes and seeds (strategy minus Top-K, mean ± s.e.):", "",
             "| scene | strategy | episodes | progress (points) | accel. (m/s^2) | collision (points) | "
             "more progress in |", "|---|---|---|---|---|---|---|"]
    for r in sorted(paired, key=lambda r: (r["scene_type"], r["strategy"])):
        kind, *opts = r["strategy"].split("+")
        name = "+".join([LABELS.get(kind, kind), *opts])
        se_p = "n/a" if r["d_progress_se"] is None else f"{100 * r['d_progress_se']:.1f}"
        se_a = "n/a" if r["d_accel_se"] is None else f"{r['d_accel_se']:.2f}"
        lines.append(f"| {r['scene_type']} | {name} | {r['n']} | {100 * r['d_progress_mean']:+.1f} ± {se_p} | "
                     f"{r['d_accel_mean']:+.2f} ± {se_a} | {100 * r['d_collision_mean']:+.1f} | "
                     f"{100 * r['progress_wins']:.0f}% |")
    return "\n".join(lines) + "\n"


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def write_outputs(out_dir: str | Path, rows: Sequence[SceneMetrics], config: dict,
                  kept: dict | None = None, scenes: Sequence[tuple[Scenario, str]] = (),
                  gif_stride: int = 2) -> dict:
    """Write per_scene.json / .csv, summary.json, table.md and GIFs; returns the summary."""
    out = Path(out_dir)
    per = [r.as_dict() for r in rows]
    atomic_write_json(out / "per_scene.json", {"rows": per})
    buf = io.StringIO()
    if per:
        w = csv.DictWriter(buf, fieldnames=list(per[0]))
        w.writeheader()
        w.writerows(per)
    atomic_write_text(out / "per_scene.csv", buf.getvalue())
    paired = [{k: _clean(v) for k, v in r.items()} for r in paired_differences(rows)]
    summary = {"rows": summary_rows(rows), "paired": paired, "config": config}
    atomic_write_json(out / "summary.json", summary)
    table = markdown_table(summary["rows"])
    if paired:
        table += "\n" + paired_table(paired)
    atomic_write_text(out / "table.md", "# Closed-loop planning\n\n" + table)
    if kept:
        by_id = {s.scenario_id[0]: s for s, _ in scenes}
        for sid, trajs in kept.items():
            names = list(trajs)[:2]
            if len(names) == 2 and sid in by_id:
                write_side_by_side(by_id[sid], [trajs[n] for n in names], names, out / "gifs" / f"{sid}.gif",
                                   stride=gif_stride)
    return summary


def write_side_by_side(scn: Scenario, trajs: Sequence[torch.Tensor], names: Sequence[str], path: Path,
                       stride: int = 2) -> Path:
    """A GIF with one panel per strategy (executed worlds [A, 91, 3]) on the same scene."""
    from grbo.viz.video import render_animation  # matplotlib only when drawing

    steps = list(range(0, 91, max(1, stride)))
    titles = [LABELS.get(n.split("+")[0], n) + "".join(f" +{o}" for o in n.split("+")[1:]) for n in names]
    return render_animation(scn, path, list(trajs), titles=titles, steps=steps, fps=10.0 / max(1, stride))


UNPROTECTED_CONTROLS = ("two_way_stop", "all_way_stop", "yield")


def synthetic_scenes(max_per_type: int, seed: int = 0, max_attempts: int = 400,
                     types: tuple[str, ...] = ("straight", "right_turn")) -> list[tuple[Scenario, str]]:
    """Generated unprotected-junction scenes (``grbo.data.synth``, junction control cycling over
    stop / yield kinds) until each type has ``max_per_type`` scenes or ``max_attempts`` ran out."""
    from grbo.data.synth import generate_scene

    out: list[tuple[Scenario, str]] = []
    count = {t: 0 for t in types}
    for i in range(max_attempts):
        if all(c >= max_per_type for c in count.values()):
            break
        scn = generate_scene(seed, i, control=UNPROTECTED_CONTROLS[i % len(UNPROTECTED_CONTROLS)])
        info = classify_scene(scn)
        if info.scene_type in count and info.unprotected and count[info.scene_type] < max_per_type:
            out.append((scn, info.scene_type))
            count[info.scene_type] += 1
    return out


def load_study_scenes(data: str | Sequence[str] | None = None, scene_list: str | Path | None = None,
                      synthetic: int = 0, synthetic_seed: int = 0,
                      max_per_type: int | None = None) -> list[tuple[Scenario, str]]:
    """Scenes of the study: from files (classified, or typed by a scene list's keys) plus
    ``synthetic`` generated scenes per type."""
    from grbo.data.womd import read_scenarios
    from grbo.plan.scenes import load_scene_list

    out: list[tuple[Scenario, str]] = []
    if data:
        if scene_list is not None:
            listed = load_scene_list(scene_list).items()
            wanted = {sid: t for t, ids in listed if t != "scenes" for sid in ids}
            typed = [(s, wanted[s.scenario_id[0]]) for s in read_scenarios(data)
                     if s.scenario_id[0] in wanted]
            count: dict[str, int] = {}
            for s, t in typed:
                if max_per_type is None or count.get(t, 0) < max_per_type:
                    out.append((s, t))
                    count[t] = count.get(t, 0) + 1
        else:
            out += select_for_study(read_scenarios(data), max_per_type=max_per_type)
    if synthetic:
        out += synthetic_scenes(synthetic, synthetic_seed)
    return out


def run_closed_loop_study(checkpoint: str | Path | None = None, *, policy: Any = None,
                          data: str | Sequence[str] | None = None, scene_list: str | Path | None = None,
                          synthetic: int = 0, synthetic_seed: int = 0, max_per_type: int | None = None,
                          out_dir: str | Path = "results/closed_loop", cfg: StudyConfig = StudyConfig(),
                          scenes: Sequence[tuple[Scenario, str]] | None = None, device: str = "cpu",
                          log: Callable[[str], None] = print) -> dict:
    """Run the closed-loop study and write ``out_dir``/summary.json (rows {strategy, scene_type,
    progress_mean, progress_std, accel_mean, accel_std, collision_rate, consistency_mean, scenes,
    seeds, ...}, config), table.md, per_scene.json/.csv, scenes.json and gifs/. Give a
    ``checkpoint`` (``grbo.model.checkpoint``) or a loaded ``policy``; scenes from ``data``
    (optionally restricted/typed by ``scene_list``) and/or ``synthetic`` generated ones per type,
    or ready ``scenes`` [(Scenario, scene_type)]. Returns the summary dict."""
    from grbo.plan.scenes import save_scene_list

    meta: dict[str, Any] = {}
    if policy is None:
        if checkpoint is None:
            raise ConfigError("run_closed_loop_study: give checkpoint or policy")
        from grbo.model.checkpoint import load_policy

        policy, _vocab, meta = load_policy(checkpoint, device)
    if hasattr(policy, "eval"):
        policy.eval()
    model_cfg = getattr(policy, "cfg", None)
    if model_cfg is not None and not getattr(model_cfg, "use_goal", True):
        log("plan/ warning: the policy has no goal input (ModelConfig.use_goal=False); the ego plans "
            "without its goal (train with configs/experiment/pretrain_goal_nano.yaml)")
    scenes = list(scenes or []) + load_study_scenes(data, scene_list, synthetic, synthetic_seed, max_per_type)
    if not scenes:
        raise ConfigError("run_closed_loop_study: no unprotected straight / right-turn scenes in "
                          f"data={data!r} "
                          f"scene_list={scene_list!r} synthetic={synthetic}")
    if cfg.crop_radius is not None:
        scenes = [(crop_agents(s, cfg.crop_radius), t) for s, t in scenes]
    scenes = [(s.to(device), t) for s, t in scenes]
    out = Path(out_dir)
    sel: dict[str, Any] = {}
    for s, t in scenes:
        sel.setdefault(t, []).append(s.scenario_id[0])
    save_scene_list(out / "scenes.json", sel, data=str(data), synthetic=synthetic,
                    synthetic_seed=synthetic_seed)
    log(f"plan/ {len(scenes)} scenes ({ {t: len(v) for t, v in sel.items()} }), strategies {cfg.strategies}, "
        f"seeds {cfg.seeds}")
    t0 = time.perf_counter()
    rows, kept = run_scenes(policy, scenes, cfg, log=log, keep=cfg.gif_scenes)
    config = {**cfg.to_dict(), "checkpoint": str(checkpoint) if checkpoint else None, "data": data,
              "scene_list": str(scene_list) if scene_list else None, "synthetic": synthetic,
              "synthetic_seed": synthetic_seed, "device": device, "torch_threads": torch.get_num_threads(),
              "wall_s": round(time.perf_counter() - t0, 1), "model": _jsonable(model_cfg),
              "checkpoint_meta": {k: v for k, v in meta.items() if isinstance(v, (str, int, float))}}
    return write_outputs(out, rows, config, kept, scenes, cfg.gif_stride)


def _jsonable(x: Any) -> Any:
    if x is None or isinstance(x, (str, int, float, bool, list, dict)):
        return x
    return x.to_dict() if hasattr(x, "to_dict") else str(x)
