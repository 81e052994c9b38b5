"""Pre-training throughput (scenes/s) and peak memory for SMART-nano and -mini on 4-scene batches.

    .venv/bin/python benchmarks/bench_train.py --out benchmarks/results [--models nano mini]
        [--steps 4] [--warmup 2] [--threads 2] [--data real|synth]

Each model trains in its own subprocess (so peak RSS is that model's alone) through the real path:
``grbo.train.loop.run_pretrain`` (Lightning loop, data loading, tokenization, forward, backward,
AdamW, grad clipping). scenes/s = 4 / step period, median over the steps after ``--warmup``.
``real`` uses the 17 WOMD scenes in ../shared/data/womd (what the CAT-K reference figures were
measured on) with a 2048-token vocabulary built from them; ``synth`` uses generated scenes.
Reference (issue 3): CAT-K SMART-nano ~0.5 scenes/s at 6.7 GB peak on this CPU (2 threads).
Writes ``bench_train.json`` and ``bench_train.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "womd"
CATK_NANO = {"scenes_per_s": 0.5, "peak_gb": 6.7}
CATK_TINY = {"scenes_per_s": 0.07, "peak_gb": 18.8}


def _vocab(data: str, work: Path) -> tuple[Path, list[str]]:
    """A 2048-token vocabulary of the benchmark scenes (built once per run)."""
    from grbo.tokens.build import BuildConfig, build_vocab

    if data == "real":
        from grbo.data.womd import read_scenarios

        scenes, paths = list(read_scenarios(str(SHARED))), [str(SHARED)]
    else:
        from grbo.data.synth import generate

        scenes, paths = list(generate(16, 0)), []
    path = work / "vocab.npz"
    build_vocab(scenes, BuildConfig(size=2048, fill_pool=50_000)).save(path)
    return path, paths


def worker(args: argparse.Namespace) -> None:
    """Train one model for warmup + steps and print a JSON line of its figures."""
    import torch

    from grbo.train.config import PretrainConfig, load_config
    from grbo.train.loop import run_pretrain

    torch.set_num_threads(args.threads)
    data = [f"data.train=[{args.paths}]", "data.synthetic=null"] if args.paths else \
        ["data.train=[]", "data.synthetic={num_scenes: 16, seed: 0}"]
    out = Path(args.work) / f"run_{args.worker}"
    cfg = load_config(PretrainConfig, REPO / "configs" / "train" / "pretrain_nano.yaml", [
        f"model.preset={args.worker}", f"vocab={args.vocab}", *data, "data.in_memory=true",
        "data.num_workers=0", "data.batch_size=4", f"trainer.max_steps={args.warmup + args.steps}",
        "trainer.log_every=1", "trainer.checkpoint_every=100000", "trainer.progress_bar=false",
        f"trainer.precision={args.precision}", f"trainer.out_dir={out}", "optim.warmup_steps=0"])
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    run_pretrain(cfg)
    wall = time.perf_counter() - t0
    rows = list(csv.DictReader(open(sorted((out / "csv").glob("version_*/metrics.csv"))[-1])))
    rates = [float(r["train/scenes_per_s"]) for r in rows if r.get("train/scenes_per_s")]
    rates = rates[max(args.warmup - 1, 0):]
    from grbo.model.policy import SmartPolicy, count_parameters
    from grbo.tokens.vocab import MotionVocab

    params = count_parameters(SmartPolicy(cfg.model, MotionVocab.load(args.vocab)))
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    res = {"model": args.worker, "parameters": params, "scenes_per_s": statistics.median(rates),
           "scenes_per_s_all": rates,
           "peak_rss_gb": rss_gb, "wall_s": wall, "device": "cuda" if torch.cuda.is_available() else "cpu",
           "threads": args.threads, "precision": args.precision,
           "load_average_1min_end": os.getloadavg()[0]}  # other processes on the machine skew CPU timings
    if torch.cuda.is_available():
        res["gpu"] = torch.cuda.get_device_name(0)
        res["peak_gpu_gb"] = torch.cuda.max_memory_allocated() / 2**30
    print("BENCH " + json.dumps(res), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    p.add_argument("--models", nargs="+", default=["nano", "mini"])
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--data", default="real" if SHARED.is_dir() else "synth", choices=["real", "synth"])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    p.add_argument("--vocab", help=argparse.SUPPRESS)
    p.add_argument("--paths", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        worker(args)
        return
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    vocab, paths = _vocab(args.data, work)
    results = []
    for m in args.models:
        cmd = [sys.executable, __file__, "--worker", m, "--work", str(work), "--vocab", str(vocab),
               "--paths", ",".join(paths), "--steps", str(args.steps), "--warmup", str(args.warmup),
               "--threads", str(args.threads), "--precision", args.precision]
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
        line = [x for x in proc.stdout.splitlines() if x.startswith("BENCH ")]
        if proc.returncode or not line:
            raise SystemExit(f"bench worker {m} failed:\n{proc.stderr[-3000:]}")
        results.append(json.loads(line[-1][6:]))
        r = results[-1]
        print(f"{m}: {r['scenes_per_s']:.3f} scenes/s, peak RSS {r['peak_rss_gb']:.2f} GB")
    write(Path(args.out), results, args)


def write(out: Path, results: list[dict], args: argparse.Namespace) -> None:
    from grbo.fsutil import atomic_write_json, atomic_write_text

    nano = next((r for r in results if r["model"] == "nano"), None)
    summary = {"benchmark": "pretrain throughput", "batch_scenes": 4, "data": args.data,
               "steps": args.steps, "warmup": args.warmup,
               "machine": platform.processor() or platform.machine(),
               "catk_reference_cpu": {"nano": CATK_NANO, "tiny": CATK_TINY}, "results": results}
    if nano is not None:
        summary["nano_vs_catk"] = {"speedup": nano["scenes_per_s"] / CATK_NANO["scenes_per_s"],
                                   "memory_ratio": nano["peak_rss_gb"] / CATK_NANO["peak_gb"],
                                   "target": "speedup >= 3 and memory_ratio <= 1/3"}
    atomic_write_json(out / "bench_train.json", summary)
    lines = ["# Pre-training throughput (4-scene batches)", "",
             f"data: {args.data}; {args.steps} timed steps after {args.warmup} warm-up; "
             f"threads {args.threads}; precision {args.precision}", "",
             "| model | device | scenes/s | peak RSS (GB) | peak GPU (GB) |", "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['model']} | {r.get('gpu', r['device'])} | {r['scenes_per_s']:.3f} | "
                     f"{r['peak_rss_gb']:.2f} | {r.get('peak_gpu_gb', float('nan')):.2f} |")
    lines.append("load average at the end of each run: "
                 + ", ".join(f"{r['model']} {r.get('load_average_1min_end', float('nan')):.1f}" for r in results))
    lines += ["", f"CAT-K reference (same CPU, nano): {CATK_NANO['scenes_per_s']} scenes/s, "
              f"{CATK_NANO['peak_gb']} GB peak."]
    if nano is not None:
        lines.append(f"nano vs CAT-K: {summary['nano_vs_catk']['speedup']:.2f}x throughput, "
                     f"{summary['nano_vs_catk']['memory_ratio']:.2f}x memory (target >= 3x, <= 0.33x).")
    atomic_write_text(out / "bench_train.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
