"""Benchmark the synthetic traffic generator and the renderer (one process, one core).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_synth.py --out benchmarks/results [--scenes 20]

Reports generator throughput (scenes/s, overall and per junction control), log statistics of the
generated scenes (agents per scene, vehicle speed percentiles, share of agents within 10 m of a
moving agent, log overlap share) and rendering speed (PNG frames/s, animation frames/s with the
blitted renderer, GIF encoding). Writes ``bench_synth.json`` and ``bench_synth.md``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from grbo.data.synth import CONTROLS, generate, generate_scene
from grbo.data.synth.checks import near_moving_share, overlap_share, vehicle_speeds
from grbo.fsutil import atomic_write_json, atomic_write_text


def bench_generator(n: int, seed: int) -> tuple[dict, list]:
    t0 = time.perf_counter()
    scenes = list(generate(n, seed))
    dt = time.perf_counter() - t0
    per_control = {}
    for c in CONTROLS:
        t1 = time.perf_counter()
        for i in range(max(n // 4, 2)):
            generate_scene(seed + 1, i, control=c)
        per_control[c] = round(max(n // 4, 2) / (time.perf_counter() - t1), 2)
    return {
        "scenes": n,
        "seconds": round(dt, 2),
        "scenes_per_s": round(n / dt, 2),
        "scenes_per_s_by_control": per_control,
    }, scenes


def log_stats(scenes: list) -> dict:
    counts = [int(s.agents.mask.sum()) for s in scenes]
    hit = sum(overlap_share(s)[0] for s in scenes)
    speed = np.concatenate([vehicle_speeds(s) for s in scenes])
    return {
        "agents_per_scene_mean": round(float(np.mean(counts)), 1),
        "agents_min": min(counts),
        "agents_max": max(counts),
        "vehicle_speed_p10_p50_p90": [round(float(x), 2) for x in np.percentile(speed, [10, 50, 90])],
        "near_moving_10m_share": round(float(np.mean([near_moving_share(s) for s in scenes])), 3),
        "overlap_agents": hit,
        "agents": sum(counts),
        "overlap_share": round(hit / sum(counts), 5),
    }


def bench_render(scn) -> dict:
    from grbo.viz.render import save_png
    from grbo.viz.video import animation_frames, write_frames

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for t in range(0, 91, 30):
            save_png(scn, f"{tmp}/f{t}.png", t=t)
        png = 4 / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        frames = animation_frames(scn)
        anim = len(frames) / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        write_frames(frames, f"{tmp}/a.gif")
        gif = time.perf_counter() - t0
    return {
        "png_frames_per_s": round(png, 2),
        "animation_frames_per_s": round(anim, 1),
        "gif_encode_s_91_frames": round(gif, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    gen, scenes = bench_generator(args.scenes, args.seed)
    res = {"generator": gen, "log_stats": log_stats(scenes), "render": bench_render(scenes[0])}
    out = Path(args.out)
    atomic_write_json(out / "bench_synth.json", res)
    md = ["# bench_synth", "", "| metric | value |", "|---|---|"]
    for group, vals in res.items():
        for k, v in vals.items():
            md.append(f"| {group}.{k} | {v} |")
    atomic_write_text(out / "bench_synth.md", "\n".join(md) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
