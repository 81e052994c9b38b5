"""Closed-loop planning cost: wall time per replanning step (CPU by default) and how it grows with
the number of candidate rollouts, for SMART-nano (random weights: the cost does not depend on them)
on a generated junction scene and, when present, a real WOMD scene.

    .venv/bin/python benchmarks/bench_plan.py --out benchmarks/results

Each point runs ``--replans`` replanning steps of the hybrid strategy (half Warm-K, half Top-K)
and reports the median step time after the first (which also encodes the map), plus the share of
one step spent in the rollout engine. Writes bench_plan.json and bench_plan.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from grbo.fsutil import atomic_write_json, atomic_write_text  # noqa: E402
from grbo.model.config import ModelConfig  # noqa: E402
from grbo.model.policy import SmartPolicy  # noqa: E402
from grbo.plan.cost import SimStepCost  # noqa: E402
from grbo.plan.planner import ClosedLoopPlanner, PlannerConfig  # noqa: E402
from grbo.plan.source import EngineSource  # noqa: E402
from grbo.sampling.best_of_n import BestOfNConfig  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd" / "smart_1b076986122dc653.tfrecord"


class TimedSource(EngineSource):
    """EngineSource that accumulates the time spent inside it."""

    spent = 0.0

    def __call__(self, *args, **kw):
        t0 = time.perf_counter()
        try:
            return super().__call__(*args, **kw)
        finally:
            self.spent += time.perf_counter() - t0


def scenes() -> list[tuple[str, object]]:
    from grbo.data.synth import generate_scene

    out = [("synthetic 4-way", generate_scene(0, 1, control="two_way_stop"))]
    if REAL.exists():
        from grbo.data.womd import read_scenarios

        out.append((f"real {REAL.stem}", next(iter(read_scenarios(REAL)))))
    return out


def bench_point(policy: SmartPolicy, scn, n: int, replans: int, device: str) -> dict:
    bon = BestOfNConfig(n_warm=max(n // 2, 0), n_topk=n - n // 2, k=8)
    src = TimedSource(policy, k=8)
    pcfg = PlannerConfig(strategy="hybrid", bon=bon, num_replans=replans)
    planner = ClosedLoopPlanner(src, SimStepCost(), pcfg)
    res = planner.run(scn.to(device), seed=0)
    steps = res.replan_s.tolist()
    steady = steps[1:] or steps
    return {"candidates": n, "first_step_s": round(steps[0], 4),
            "step_s_median": round(statistics.median(steady), 4),
            "rollout_share": round(src.spent / sum(steps), 3), "agents": int(scn.agents.sim_mask.sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--candidates", default="1,2,4,8,16,32")
    ap.add_argument("--replans", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.load(Path(__file__).resolve().parents[1] / "grbo" / "tokens" / "default_vocab.npz")
    mcfg = ModelConfig.preset("nano", vocab_size=vocab.size, use_goal=True)
    policy = SmartPolicy(mcfg, vocab.to(args.device))
    policy = policy.to(args.device).eval()
    counts = [int(x) for x in args.candidates.split(",")]
    results = []
    for name, scn in scenes():
        for n in counts:
            point = {"scene": name, **bench_point(policy, scn, n, args.replans, args.device)}
            print(point, flush=True)
            results.append(point)
    device = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    payload = {"device": device, "threads": args.threads, "replans": args.replans, "model": "nano (use_goal)",
               "vocab_size": vocab.size, "results": results}
    out = Path(args.out)
    atomic_write_json(out / "bench_plan.json", payload)
    title = f"# Closed-loop planning cost ({device}, {args.threads} thread(s), nano, K={vocab.size})"
    lines = [title, "",
             "| scene | agents | candidates | first step (s) | step, median (s) | rollout share |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['agents']} | {r['candidates']} | {r['first_step_s']:.3f} | "
              f"{r['step_s_median']:.3f} | {r['rollout_share']:.2f} |" for r in results]
    atomic_write_text(out / "bench_plan.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
