"""Pre-training throughput (scenes/s) and peak memory for SMART-nano, -mini (and -tiny) on 4-scene batches.

    .venv/bin/python benchmarks/bench_train.py --out benchmarks/results [--models nano mini]
        [--steps 4] [--warmup 2] [--threads 2] [--data real|synth] [--precision fp32 bf16] [--ddp N]
        [--compare-set model.recompute_attention=true]

Each model trains in its own subprocess (so peak RSS is that model's alone) through the real path:
``grbo.train.loop.run_pretrain`` (Lightning loop, data loading, tokenization, forward, backward,
AdamW, grad clipping). scenes/s = 4 / step period, median over the steps after ``--warmup``;
every (model, precision) pair runs one after another in the same invocation (ratios side by side).
``bf16`` is Lightning's bf16-mixed autocast (AMX matmuls on Sapphire Rapids CPUs).
``--ddp N``: the same 4-scene global batch as N DDP processes on the CPU (``trainer.strategy=ddp``,
gloo), 4 / N scenes and ``--threads`` threads each; peak RSS is then the sum of the processes' peaks.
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
CATK = {"nano": CATK_NANO, "tiny": CATK_TINY}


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
    out = Path(args.work) / f"run_{args.worker}_{args.precision[0]}"
    cfg = load_config(PretrainConfig, REPO / "configs" / "train" / "pretrain_nano.yaml", [
        f"model.preset={args.worker}", f"vocab={args.vocab}", *data, "data.in_memory=true",
        "data.num_workers=0", "data.batch_size=4", f"trainer.max_steps={args.warmup + args.steps}",
        "trainer.log_every=1", "trainer.checkpoint_every=100000", "trainer.progress_bar=false",
        f"trainer.precision={args.precision[0]}", *args.set, f"trainer.out_dir={out}", "optim.warmup_steps=0"])
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    run_pretrain(cfg)
    wall = time.perf_counter() - t0
    logs = sorted((out / "csv").glob("version_*/metrics.csv"), key=lambda f: int(f.parent.name.split("_")[1]))
    rows = list(csv.DictReader(open(logs[-1])))  # the newest run (version_10 sorts after version_9)
    rates = [float(r["train/scenes_per_s"]) for r in rows if r.get("train/scenes_per_s")]
    rates = rates[max(args.warmup - 1, 0):]
    from grbo.model.policy import SmartPolicy, count_parameters
    from grbo.tokens.vocab import MotionVocab

    params = count_parameters(SmartPolicy(cfg.model, MotionVocab.load(args.vocab)))
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    res = {"model": args.worker, "parameters": params, "scenes_per_s": statistics.median(rates),
           "scenes_per_s_all": rates,
           "peak_rss_gb": rss_gb, "wall_s": wall, "device": "cuda" if torch.cuda.is_available() else "cpu",
           "threads": args.threads, "precision": args.precision[0],
           "recompute_edges": cfg.model.recompute_edges, "load_average_1min_start": load_start,
           "load_average_1min_end": os.getloadavg()[0]}  # other processes on the machine skew CPU timings
    if torch.cuda.is_available():
        res["gpu"] = torch.cuda.get_device_name(0)
        res["peak_gpu_gb"] = torch.cuda.max_memory_allocated() / 2**30
    res["rank"] = int(os.environ.get("LOCAL_RANK", "0"))
    print("BENCH " + json.dumps(res), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    p.add_argument("--models", nargs="+", default=["nano", "mini"])
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--data", default="real" if SHARED.is_dir() else "synth", choices=["real", "synth"])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    p.add_argument("--vocab", help=argparse.SUPPRESS)
    p.add_argument("--paths", default="", help=argparse.SUPPRESS)
    p.add_argument("--set", nargs="*", default=[], help="extra key=value config overrides, e.g. "
                   "model.recompute_edges=false")
    p.add_argument("--malloc-mmap-threshold", type=int, default=0,
                   help="bytes; glibc MALLOC_MMAP_THRESHOLD_ for the workers (0: glibc's dynamic default)")
    p.add_argument("--ddp", type=int, default=1, help="DDP processes on the CPU sharing each 4-scene batch")
    p.add_argument("--compare-set", nargs="*", default=[],
                   help="run every model a second time with these key=value overrides added, side by side "
                   "(e.g. model.recompute_attention=true)")
    p.add_argument("--baseline", action="store_true",
                   help="also run nano fp32 with model.recompute_edges=false and the glibc default allocator")
    args = p.parse_args()
    if args.worker:
        worker(args)
        return
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    print(f"data: {args.data}" + ("" if SHARED.is_dir() else f" ({SHARED} not found)"), flush=True)
    vocab, paths = _vocab(args.data, work)
    if 4 % args.ddp:
        raise SystemExit(f"--ddp {args.ddp}: must divide the 4-scene batch")
    ddp = [f"trainer.devices={args.ddp}", "trainer.strategy=ddp", "trainer.accelerator=cpu",
           f"data.batch_size={4 // args.ddp}"] if args.ddp > 1 else []
    name = "current" if args.ddp == 1 else f"ddp x{args.ddp}"
    variants = [([], name)]
    if args.compare_set:
        variants.append((args.compare_set, f"{name} + {' '.join(args.compare_set)}"))
    runs = [(m, prec, [*ddp, *args.set, *extra], args.malloc_mmap_threshold, label)
            for m in args.models for prec in args.precision for extra, label in variants]
    if args.baseline:  # the previous training path, side by side: edge intermediates stored, glibc default
        runs.insert(0, ("nano", "fp32", [*args.set, "model.recompute_edges=false"], 0, "baseline"))
    results = []
    for m, prec, sets, mmap, variant in runs:
        r = _run(args, work, vocab, paths, m, prec, sets, mmap)
        r["variant"] = variant
        results.append(r)
        print(f"{m} {prec} {variant}: {r['scenes_per_s']:.3f} scenes/s, peak RSS {r['peak_rss_gb']:.2f} GB, "
              f"load {r['load_average_1min_start']:.1f}-{r['load_average_1min_end']:.1f}", flush=True)
    write(Path(args.out), results, args)


def _run(args: argparse.Namespace, work: Path, vocab: Path, paths: list[str], model: str, prec: str,
         sets: list[str], mmap_threshold: int) -> dict:
    """One worker subprocess -> its JSON figures. ``mmap_threshold`` > 0 fixes glibc's mmap
    threshold (allocations above it are returned to the system when freed; 0: glibc default)."""
    cmd = [sys.executable, __file__, "--worker", model, "--work", str(work), "--vocab", str(vocab),
           "--paths", ",".join(paths), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--precision", prec, "--set", *sets]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    if mmap_threshold > 0:
        env["MALLOC_MMAP_THRESHOLD_"] = str(mmap_threshold)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    lines = [json.loads(x[6:]) for x in proc.stdout.splitlines() if x.startswith("BENCH ")]
    if proc.returncode or not lines:
        raise SystemExit(f"bench worker {model} {prec} failed:\n{proc.stderr[-3000:]}")
    ranks = {r["rank"]: r for r in lines}  # DDP: every process prints its own line
    res = dict(ranks[0])
    res.update(overrides=sets, malloc_mmap_threshold=mmap_threshold, processes=len(ranks),
               peak_rss_gb=sum(r["peak_rss_gb"] for r in ranks.values()),
               peak_rss_gb_per_process=[ranks[k]["peak_rss_gb"] for k in sorted(ranks)])
    return res


def write(out: Path, results: list[dict], args: argparse.Namespace) -> None:
    from grbo.fsutil import atomic_write_json, atomic_write_text

    for r in results:
        ref = CATK.get(r["model"])
        r["vs_catk"] = None if ref is None else {"speedup": r["scenes_per_s"] / ref["scenes_per_s"],
                                                 "memory_ratio": r["peak_rss_gb"] / ref["peak_gb"]}
    summary = {"benchmark": "pretrain throughput", "batch_scenes": 4, "data": args.data,
               "steps": args.steps, "warmup": args.warmup, "overrides": args.set,
               "machine": platform.processor() or platform.machine(),
               "catk_reference_cpu": {"nano": CATK_NANO, "tiny": CATK_TINY},
               "target": "speedup >= 3 and memory_ratio <= 1/3 against CAT-K of the same size",
               "results": results}
    atomic_write_json(out / "bench_train.json", summary)
    lines = ["# Pre-training throughput (4-scene batches)", "",
             f"data: {args.data}; {args.steps} timed steps after {args.warmup} warm-up (median); "
             f"threads {args.threads}; overrides {args.set or 'none'}", "",
             "| model | variant | precision | device | scenes/s | peak RSS (GB) | peak GPU (GB) | "
             "load avg (start-end) | vs CAT-K of its size: speed, memory |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        v = r["vs_catk"]
        versus = "no reference" if v is None else f"{v['speedup']:.2f}x, {v['memory_ratio']:.2f}x"
        lines.append(f"| {r['model']} | {r.get('variant', 'current')} | {r['precision']} | "
                     f"{r.get('gpu', r['device'])} | {r['scenes_per_s']:.3f} | "
                     f"{r['peak_rss_gb']:.2f} | {r.get('peak_gpu_gb', float('nan')):.2f} | "
                     f"{r.get('load_average_1min_start', float('nan')):.1f}-"
                     f"{r.get('load_average_1min_end', float('nan')):.1f} | "
                     f"{versus} |")
    lines += ["", f"CAT-K reference (same CPU, fp32): nano {CATK_NANO['scenes_per_s']} scenes/s at "
              f"{CATK_NANO['peak_gb']} GB peak, tiny {CATK_TINY['scenes_per_s']} at {CATK_TINY['peak_gb']} GB; "
              "target >= 3x throughput at <= 0.33x memory.",
              "variant current: the model defaults (recompute_edges on), glibc mmap threshold "
              f"{args.malloc_mmap_threshold or 'default (dynamic)'}; baseline: recompute_edges=false, "
              "glibc default allocator; a variant named by overrides (--compare-set): current plus them.",
              "The machine has 2 cores shared with other jobs: a load average above the thread count "
              "means the timings are slowed by them."]
    atomic_write_text(out / "bench_train.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
