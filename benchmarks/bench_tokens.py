"""Speed of the token module: vocabulary building, tokenization and map segmentation.

    .venv/bin/python benchmarks/bench_tokens.py --out benchmarks/results [--data DIR]

Uses the real scenes in ``--data`` (default ``../shared/data/womd``): k-disk build of a 2048-token
vocabulary (window collection and clustering timed apart), ``tokenize`` of all 17 scenes batched
and one by one, and ``segment_map`` per scene. Writes ``bench_tokens.json`` and ``bench_tokens.md``.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

from grbo.data.scenario import collate
from grbo.data.womd import read_scenarios
from grbo.fsutil import atomic_write_json, atomic_write_text
from grbo.tokens.build import BuildConfig, build_from_windows, scene_windows
from grbo.tokens.map_tokens import segment_map
from grbo.tokens.match import tokenize


def _best(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/womd")
    args = parser.parse_args()
    scenes = list(read_scenarios(sorted(args.data.glob("*.tfrecord"))))
    res: dict = {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                 "num_scenes": len(scenes)}

    t0 = time.perf_counter()
    per = [[], [], []]
    for s in scenes:
        for t, w in enumerate(scene_windows(s)):
            per[t].append(w)
    res["collect_s_per_scene"] = (time.perf_counter() - t0) / len(scenes)
    windows = [np.concatenate(p) for p in per]
    t0 = time.perf_counter()
    vocab = build_from_windows(windows, BuildConfig())
    res["cluster_s"] = time.perf_counter() - t0
    res["num_data_tokens"] = vocab.meta["num_data_tokens"]
    rng = np.random.default_rng(0)  # ~20x the samples (as from ~350 scenes): jittered copies
    big = [np.concatenate([w] * 20) + rng.normal(0, 0.02, (20 * len(w), 6, 3)).astype(np.float32)
           for w in windows]
    t0 = time.perf_counter()
    build_from_windows(big, BuildConfig())
    res["cluster_s_20x_samples"] = time.perf_counter() - t0
    res["samples_20x"] = [len(w) for w in big]

    batch = collate(scenes)
    agents = int(batch.agents.mask.sum())
    res["tokenize_batched_s"] = _best(lambda: tokenize(batch, vocab))
    res["tokenize_one_by_one_s"] = _best(lambda: [tokenize(s, vocab) for s in scenes])
    res["tokenize_agents_per_s"] = agents / res["tokenize_batched_s"]
    seg = [_best(lambda s=s: segment_map(s)) for s in scenes]
    res["segment_map_ms_median"] = 1000 * float(np.median(seg))
    res["segment_map_ms_max"] = 1000 * float(np.max(seg))
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "bench_tokens.json", res)
    md = ["# bench_tokens", "",
          f"{len(scenes)} real scenes, {agents} agents, {res['threads']} torch threads", "",
          f"- window collection: {1000 * res['collect_s_per_scene']:.1f} ms/scene",
          f"- k-disk clustering, 2048 tokens x 3 types: {res['cluster_s']:.1f} s "
          f"({res['cluster_s_20x_samples']:.1f} s with 20x the samples {res['samples_20x']})",
          f"- tokenize: {res['tokenize_batched_s']:.2f} s batched, "
          f"{res['tokenize_one_by_one_s']:.2f} s one by one "
          f"({res['tokenize_agents_per_s']:.0f} agents/s batched)",
          f"- segment_map: median {res['segment_map_ms_median']:.1f} ms, "
          f"max {res['segment_map_ms_max']:.1f} ms per scene"]
    atomic_write_text(args.out / "bench_tokens.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
