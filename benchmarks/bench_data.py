"""Data-layer throughput: CRC-32C, WOMD reading (parse + convert) with 1 and 2 workers on the
real scenes and on synthetic shards, the prepared cache, and the synthetic generator.

    .venv/bin/python benchmarks/bench_data.py --out benchmarks/results [--repeat 4] [--synth 6]

Writes ``bench_data.json`` and ``bench_data.md`` to ``--out``. All timings in one run, on this
machine's CPU; ``OMP_NUM_THREADS=1`` is set for the process and its workers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from grbo.data import womd_proto as P  # noqa: E402
from grbo.data.cache import prepare  # noqa: E402
from grbo.data.dataset import ScenarioDataset  # noqa: E402
from grbo.data.tfrecord import iter_records, masked_crc32c  # noqa: E402
from grbo.data.womd import expand_paths, scenario_from_bytes, write_scenarios  # noqa: E402

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


def reader(paths: list[Path], workers: int, repeat: int) -> dict:
    """Scenes/s and MB/s through ScenarioDataset: in-process for 1 worker, else DataLoader worker
    processes that read and collate batches of 8 scenes."""
    ds = ScenarioDataset(paths)
    nbytes = sum(Path(p).stat().st_size for p in ds.files)
    cpu = None
    if workers <= 1:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(repeat):
            for i in range(len(ds)):
                ds[i]
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    else:
        # workers collate batches of 8: one IPC hand-over per batch instead of ~30 tensors per scene
        loader = ds.loader(batch_size=8, num_workers=workers, prefetch_factor=4)
        for _ in loader:  # warm-up: start the workers
            break
        t0 = time.perf_counter()
        for _ in range(repeat):
            for _ in loader:
                pass
        dt = time.perf_counter() - t0
    n = len(ds) * repeat
    out = {
        "workers": workers,
        "scenes": n,
        "seconds": round(dt, 3),
        "scenes_per_s": round(n / dt, 1),
        "mb_per_s": round(nbytes * repeat / dt / 1e6, 1),
    }
    if cpu:
        out["scenes_per_cpu_s"] = round(n / cpu, 1)
    return out


def stages(paths: list[Path], repeat: int) -> dict:
    """Per-scene CPU milliseconds (process time, so other load on the machine does not count) of
    CRC, protobuf parse, and parse + convert, on one core."""
    data = [r.data for p in expand_paths(paths) for r in iter_records(p, check_crc=False)]
    out = {}
    for name, fn in (
        ("crc32c_ms", masked_crc32c),
        ("parse_ms", P.RawScenario.FromString),
        ("parse_convert_ms", scenario_from_bytes),
    ):
        t0 = time.process_time()
        for _ in range(repeat):
            for d in data:
                fn(d)
        out[name] = round((time.process_time() - t0) / (repeat * len(data)) * 1e3, 2)
    mb = sum(len(d) for d in data) / len(data) / 1e6
    out["mean_record_mb"] = round(mb, 3)
    out["crc32c_mb_per_s"] = round(mb / out["crc32c_ms"] * 1e3, 1)
    out["parse_convert_scenes_per_cpu_s"] = round(1e3 / out["parse_convert_ms"], 1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--synth", type=int, default=6, help="synthetic scenes to generate (0: skip)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "machine": {
            "python": sys.version.split()[0],
            "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load": [round(x, 2) for x in os.getloadavg()],
        }
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench_data_"))
    if WOMD.exists():
        real = sorted(WOMD.glob("*.tfrecord"))
        res["real_stages"] = stages(real, args.repeat)
        res["real_reader"] = [reader(real, w, args.repeat) for w in (1, 2)]
        prepare(real, tmp / "cache", workers=1, progress=False)
        res["real_cache_reader"] = [reader(tmp / "cache", w, args.repeat) for w in (1, 2)]
        res["real_cache_reader"][0]["note"] = "ScenarioDataset over the prepared cache"
    if args.synth > 0:
        try:
            from grbo.data.synth import generate
        except ImportError:
            generate = None
        if generate is not None:
            t0 = time.perf_counter()
            scenes = list(generate(args.synth, 0))
            gen_dt = time.perf_counter() - t0
            res["generator"] = {
                "scenes": args.synth,
                "seconds": round(gen_dt, 2),
                "scenes_per_s": round(args.synth / gen_dt, 2),
            }
            for k in range(2):
                write_scenarios(tmp / f"synth.tfrecord-{k:05d}-of-00002", scenes[k::2])
            shards = sorted(tmp.glob("synth.tfrecord-*"))
            res["synth_stages"] = stages(shards, args.repeat)
            res["synth_reader"] = [reader(shards, w, args.repeat * 3) for w in (1, 2)]
    (out / "bench_data.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "bench_data.md").write_text(_markdown(res))
    print(_markdown(res))
    return 0


def _markdown(res: dict) -> str:
    lines = ["# bench_data", "", f"machine: {res['machine']}, load average {res['machine'].get('load')}", ""]
    for key in ("real_stages", "synth_stages"):
        if key in res:
            lines.append(f"- {key}: " + ", ".join(f"{k} {v}" for k, v in res[key].items()))
    lines += [
        "",
        "| set | workers | scenes/s (wall) | MB/s (wall) | scenes per CPU-s |",
        "|---|--:|--:|--:|--:|",
    ]
    for key in ("real_reader", "real_cache_reader", "synth_reader"):
        for r in res.get(key, []):
            lines.append(
                f"| {key} | {r['workers']} | {r['scenes_per_s']} | {r['mb_per_s']} | "
                f"{r.get('scenes_per_cpu_s', '')} |"
            )
    if "generator" in res:
        g = res["generator"]
        lines += [
            "",
            f"generator: {g['scenes_per_s']} scenes/s ({g['scenes']} scenes in {g['seconds']} s, one core)",
        ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
