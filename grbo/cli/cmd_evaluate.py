"""``grbo evaluate``: open-loop WOSAC-protocol evaluation of a checkpoint."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from grbo.cli.options import add_edge_table
from grbo.errors import GrboError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="open-loop WOSAC evaluation: 32 rollouts of 8 s per scene, metrics and tables",
        description="Roll out a checkpoint on every scene (WOSAC protocol: joint rollouts of all agents "
                    "valid at step 10, 80 steps), score with the WOSAC realism metrics and write "
                    "metrics.json, per_scene.csv and table.md (collision rate, realism meta-metric, "
                    "interactive, map-based, kinematic; with relative change against --baseline).")
    p.add_argument("--checkpoint", required=True, help="a grbo checkpoint (.pt)")
    p.add_argument("--data", required=True, nargs="+", help="TFRecord files, globs, folders or a prepared cache")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rollouts", type=int, default=32, help="rollouts per scene (WOSAC: 32)")
    p.add_argument("--baseline", default=None, help="metrics.json (or its folder) of a baseline run")
    p.add_argument("--subset", default=None, help="scene list (JSON with scenario_ids, or one id per line)")
    p.add_argument("--select-safety-critical", type=float, default=None, metavar="FRAC",
                   help="also save the top FRAC of scenes by collision likelihood as scene list "
                        "safety_critical.json (the paper's top-10%% split: 0.1)")
    p.add_argument("--config", default="2025", choices=["2025", "2024"], help="WOSAC metrics config")
    p.add_argument("--sampler", default="top_k", help="sampler name (top_k, top_p, argmax, ...)")
    p.add_argument("--k", type=int, default=48, help="top-k (CAT-K's WOSAC setting: 48)")
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                   help="rollout compute precision (bf16: faster on AMX CPUs and GPUs)")
    add_edge_table(p, "rollouts")
    p.add_argument("--workers", type=int, default=1, help="processes over scenes (CPU; one thread each)")
    p.add_argument("--name", default=None, help="row name in the table (default: checkpoint stem)")
    p.set_defaults(func=run)


def read_scene_list(path: str | Path) -> list[str]:
    """Scene ids from a scene list: JSON (a list, or an object with ``scenario_ids``) or text lines."""
    p = Path(path)
    if not p.exists():
        raise GrboError(f"scene list not found: {p}")
    text = p.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    ids = data.get("scenario_ids") if isinstance(data, dict) else data
    if not isinstance(ids, list):
        raise GrboError(f"{p}: expected a JSON list of scenario ids or an object with 'scenario_ids'")
    return [str(i) for i in ids]


def run(args: argparse.Namespace) -> int:
    from grbo.data.dataset import load_scenarios
    from grbo.evaluation.openloop import dist_rank, evaluate_checkpoint, write_rank_rows
    from grbo.evaluation.report import load_results, select_top_fraction, write_results
    from grbo.fsutil import atomic_write_json
    from grbo.model.checkpoint import load_policy

    if args.rollouts < 1:
        raise GrboError(f"--rollouts {args.rollouts}: must be >= 1")
    baseline = load_results(args.baseline) if args.baseline else None
    load_policy(args.checkpoint, device=args.device)  # fail early on a bad checkpoint
    scenes = load_scenarios(args.data)
    if args.subset:
        wanted = read_scene_list(args.subset)
        by_id = {s.scenario_id[0]: s for s in scenes}
        missing = [i for i in wanted if i not in by_id]
        if missing:
            raise GrboError(f"--subset {args.subset}: {len(missing)} scene(s) not in --data, e.g. {missing[:3]}")
        scenes = [by_id[i] for i in wanted]
    if args.max_scenes:
        scenes = scenes[: args.max_scenes]
    if not scenes:
        raise GrboError(f"no scenes found in {args.data}")
    rank, world = dist_rank()
    mine = scenes[rank::world]
    t0 = time.time()
    rows = evaluate_checkpoint(args.checkpoint, mine, workers=args.workers, device=args.device,
                               progress=rank == 0, rollouts=args.rollouts, sampler=args.sampler,
                               sampler_kw=_sampler_kw(args), seed=args.seed, config=args.config,
                               precision=args.precision, edge_table_size=args.edge_table)
    out = Path(args.out)
    if world > 1:
        write_rank_rows(out, rank, rows)
        if rank != 0:
            return 0
        rows = _wait_for_ranks(out, world)
    name = args.name or Path(args.checkpoint).stem
    meta = {"name": name, "checkpoint": str(args.checkpoint), "data": list(args.data), "rollouts": args.rollouts,
            "config": args.config, "sampler": args.sampler, "k": args.k, "temperature": args.temperature,
            "seed": args.seed, "precision": args.precision, "edge_table": args.edge_table, "subset": args.subset,
            "seconds": round(time.time() - t0, 2)}
    res = write_results(out, rows, meta, baseline=baseline, name=name)
    if args.select_safety_critical is not None:
        ids = select_top_fraction(rows, args.select_safety_critical)
        atomic_write_json(out / "safety_critical.json", {"scenario_ids": ids, "fraction": args.select_safety_critical,
                                                         "selected_by": name, "key": "collision_rate"})
        print(f"saved {len(ids)} safety-critical scene(s) to {out / 'safety_critical.json'}")
    print((out / "table.md").read_text())
    agg = res["aggregate"]
    print(f"{agg['scenes']:.0f} scenes: collision rate {agg['collision_rate']:.4f}, "
          f"realism meta-metric {agg['realism_meta_metric']:.4f}; wrote {out}/metrics.json")
    return 0


def _sampler_kw(args: argparse.Namespace) -> dict:
    if args.sampler == "top_k":
        return {"k": args.k, "temperature": args.temperature}
    if args.sampler == "argmax":
        return {}
    return {"temperature": args.temperature}


def _wait_for_ranks(out: Path, world: int, timeout_s: float = 3600.0) -> list[dict]:
    from grbo.evaluation.openloop import gather_rank_results

    t0 = time.time()
    while not all((out / f"per_scene.rank{r}.jsonl").exists() for r in range(world)):
        if time.time() - t0 > timeout_s:
            raise GrboError(f"timed out waiting for the other {world - 1} rank(s) to write their results in {out}")
        time.sleep(2.0)
    return gather_rank_results(out, world)
