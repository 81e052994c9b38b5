"""Benchmark: WOSAC metrics time per scene, and collision-check time per step vs agents (CPU).

    .venv/bin/python benchmarks/bench_metrics.py --out benchmarks/results

1. The WOSAC test scene (637f20cafde22ff8, 50 sim agents, 4 evaluated, 32 rollouts; needs
   ``../shared/testvectors/wosac``): grbo's time for the 4 shared rollout sets next to the
   official implementation's recorded wall times (``timing_official.json``, same machine kind).
2. Scenes with 16 / 64 / 128 sim agents (8 evaluated) built on that scene's map by subsetting /
   replicating its tracks, constant-velocity rollouts.
3. ``pairwise_overlap`` per step for 16 .. 1024 random boxes, with the broad phase and as
   exact all-pairs separating-axis tests.
Writes ``bench_metrics.json`` and ``bench_metrics.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT.parent / "shared" / "testvectors" / "wosac"
sys.path.insert(0, str(ROOT / "tests"))

from grbo.fsutil import atomic_write_text  # noqa: E402
from grbo.metrics.features import prepare_context  # noqa: E402
from grbo.metrics.realism import wosac_metrics  # noqa: E402
from grbo.sim.collision import boxes_overlap, pairwise_overlap  # noqa: E402


def timed(fn, repeats: int) -> dict:
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {
        "wall_median_s": statistics.median(wall),
        "wall_min_s": min(wall),
        "cpu_median_s": statistics.median(cpu),
    }


def bench_test_scene(repeats: int) -> dict:
    from wosac_vectors import CASES, SCENE_ID, scenario_from_export

    scn = scenario_from_export()
    official = json.loads((VECTORS / "timing_official.json").read_text())["timing"][0]
    out = {"scenario_id": SCENE_ID, "cases": {}}
    for case in CASES:
        with np.load(VECTORS / f"{SCENE_ID}__{case}.npz") as f:
            ro = {k: f[k] for k in f.files}
        wosac_metrics(scn, ro, "2025")  # warm-up
        out["cases"][case] = timed(lambda: wosac_metrics(scn, ro, "2025"), repeats)  # noqa: B023 (called at once)
    ours = statistics.median(c["wall_median_s"] for c in out["cases"].values())
    off = [r["total_s"] for r in official["runs"]]
    out["grbo_wall_median_s"] = ours
    out["official_total_s"] = {
        "median": statistics.median(off),
        "min": min(off),
        "runs": off,
        "earlier_runs_readme": [57.2, 57.5, 60.0, 60.8, 61.6, 67.0],
    }
    out["speedup_vs_official_median"] = statistics.median(off) / ours
    out["speedup_vs_official_fastest"] = 57.2 / ours
    ours_cpu = statistics.median(c["cpu_median_s"] for c in out["cases"].values())
    off_cpu = statistics.median(r["process_cpu_s"] for r in official["runs"])
    out["grbo_cpu_median_s"], out["official_process_cpu_median_s"] = ours_cpu, off_cpu
    out["cpu_time_speedup"] = off_cpu / ours_cpu
    return out


def _scene_with_agents(scn, n: int, n_eval: int = 8, seed: int = 0):
    """The test scene with n sim agents: its 50 (subset keeps the evaluated ones) plus copies
    shifted sideways by multiples of 6 m with new ids."""
    a = scn.agents
    sim = (a.mask[0] & a.valid[0, :, 10]).nonzero()[:, 0]
    ev = sim[(a.is_sdc[0, sim] | a.to_predict[0, sim])]
    rest = sim[~(a.is_sdc[0, sim] | a.to_predict[0, sim])]
    base = torch.cat([ev, rest])
    reps = [base[: min(n, len(base))]]
    while sum(len(r) for r in reps) < n:
        reps.append(base[: n - sum(len(r) for r in reps)])
    idx = torch.cat(reps)
    shift = torch.cat([torch.full((len(r),), 6.0 * k) for k, r in enumerate(reps)])
    take = {f.name: getattr(a, f.name)[:, idx].clone() for f in dataclasses.fields(a)}
    take["xyz"][0, :, :, 1] += torch.where(take["valid"][0], shift[:, None], 0.0)
    take["object_id"][0] = torch.arange(n) + 10_000
    take["object_id"][0, : len(ev)] = a.object_id[0, ev]
    take["to_predict"][0] = False
    take["to_predict"][0, :n_eval] = True
    take["is_sdc"][0, len(base) :] = False  # copies are never the SDC
    agents = dataclasses.replace(a, **take)
    return dataclasses.replace(scn, agents=agents)


def _cv_rollouts(scn, r: int = 32, seed: int = 0) -> dict:
    a = scn.agents
    sim = (a.mask[0] & a.valid[0, :, 10]).nonzero()[:, 0]
    g = torch.Generator().manual_seed(seed)
    p0, v0 = a.xyz[0, sim, 10], a.velocity[0, sim, 10]
    f = 1 + 0.1 * torch.randn(r, len(sim), 1, generator=g)
    k = torch.arange(1, 81, dtype=torch.float32) * 0.1
    xy = p0[None, :, None, :2] + f[..., None] * v0[None, :, None, :] * k[None, None, :, None]
    z = p0[None, :, None, 2].expand(r, -1, 80)
    h = a.heading[0, sim, 10][None, :, None].expand(r, -1, 80)
    return {
        "x": xy[..., 0].numpy(),
        "y": xy[..., 1].numpy(),
        "z": z.numpy(),
        "heading": h.numpy(),
        "object_ids": a.object_id[0, sim].numpy(),
    }


def bench_agents(repeats: int) -> dict:
    from wosac_vectors import scenario_from_export

    base = scenario_from_export()
    out = {}
    for n in (16, 64, 128):
        scn = _scene_with_agents(base, n)
        ro = _cv_rollouts(scn)
        ctx = prepare_context(scn)
        wosac_metrics(scn, ro, "2025", ctx=ctx)
        res = timed(lambda: wosac_metrics(scn, ro, "2025"), repeats)  # noqa: B023 (called at once)
        res["evaluated"] = int(ctx.eval_pos.numel())
        out[str(n)] = res
    return out


def bench_collision(repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    out = {}
    for n in (16, 64, 128, 256, 512, 1024):
        area = 12.0 * n**0.5  # constant density, about 1 box per 144 m^2
        xy = torch.rand(n, 2, generator=g) * area
        heading = torch.rand(n, generator=g) * 6.283
        size = torch.rand(n, 2, generator=g) * torch.tensor([3.0, 1.0]) + torch.tensor([2.0, 1.0])
        valid = torch.ones(n, dtype=torch.bool)
        broad = timed(lambda: pairwise_overlap(xy, heading, size, valid), repeats)  # noqa: B023 (called at once)
        pairs = (xy[:, None], heading[:, None], size[:, None], xy[None], heading[None], size[None])
        exact = timed(lambda: boxes_overlap(*pairs), repeats)  # noqa: B023 (called at once)
        out[str(n)] = {
            "broad_phase_ms": broad["wall_median_s"] * 1e3,
            "all_pairs_exact_ms": exact["wall_median_s"] * 1e3,
        }
    return out


def write_md(res: dict) -> str:
    ts = res["test_scene"]
    lines = [
        "# bench_metrics",
        "",
        f"CPU, torch threads = {res['torch_threads']}, {res['cpu_count']} cores "
        f"(shared machine; loadavg at start {res['loadavg']})",
        "",
        "## WOSAC metrics, test scene 637f20cafde22ff8 (50 sim agents, 4 evaluated, 32 rollouts, 2025)",
        "",
        "| case | grbo wall median s | grbo CPU s |",
        "|---|---|---|",
    ]
    for case, c in ts["cases"].items():
        lines.append(f"| {case} | {c['wall_median_s']:.3f} | {c['cpu_median_s']:.3f} |")
    o = ts["official_total_s"]
    lines += [
        "",
        f"Official (same machine kind, `timing_official.json`): median {o['median']:.1f} s "
        f"(min {o['min']:.1f} s; earlier dedicated runs 57-67 s).",
        f"Speed-up: {ts['speedup_vs_official_median']:.0f}x vs the official median, "
        f"{ts['speedup_vs_official_fastest']:.0f}x vs its fastest run (wall; grbo ran on a loaded machine).",
        f"CPU time: grbo {ts['grbo_cpu_median_s']:.3f} s vs the official process CPU "
        f"{ts['official_process_cpu_median_s']:.0f} s: {ts['cpu_time_speedup']:.0f}x.",
        "",
        "## Metrics time per scene vs sim agents (8 evaluated, 32 rollouts)",
        "",
        "| sim agents | wall median s | CPU s |",
        "|---|---|---|",
    ]
    for n, c in res["agents"].items():
        lines.append(f"| {n} | {c['wall_median_s']:.3f} | {c['cpu_median_s']:.3f} |")
    lines += [
        "",
        "## Collision check per step (pairwise_overlap)",
        "",
        "| boxes | broad phase ms | all-pairs exact ms |",
        "|---|---|---|",
    ]
    for n, c in res["collision"].items():
        lines.append(f"| {n} | {c['broad_phase_ms']:.2f} | {c['all_pairs_exact_ms']:.2f} |")
    lines += [
        "",
        "GPU: no device was lent to this task; the code is device-agnostic but was not timed on CUDA.",
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1; 0: torch default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not (VECTORS / "index.json").exists():
        print(f"bench_metrics: WOSAC test vectors not found at {VECTORS}", file=sys.stderr)
        return 2
    res = {
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
        "torch": torch.__version__,
    }
    res["test_scene"] = bench_test_scene(args.repeats)
    res["agents"] = bench_agents(max(1, args.repeats // 2))
    res["collision"] = bench_collision(args.repeats)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench_metrics.json", json.dumps(res, indent=2) + "\n")
    md = write_md(res)
    atomic_write_text(out / "bench_metrics.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
