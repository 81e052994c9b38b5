"""Rollout-engine benchmark: agent-token-steps/s for 32 rollouts x 16 token steps with 16, 64 and
128 agents (SMART-nano, random weights: speed does not depend on training), the speed-up of the
KV cache over recomputing every step's prefix, peak memory, and where the time goes.

    .venv/bin/python benchmarks/bench_rollout.py --out benchmarks/results [--threads 2] [--quick]
    .venv/bin/python benchmarks/bench_rollout.py --real-only --threads 2   # -> bench_rollout_real.*
    .venv/bin/python benchmarks/bench_rollout.py --workers-compare         # -> bench_rollout_workers.*

Scenes: a real WOMD scene's map and agents (``../shared/data/womd``) with its simulated agents
copied (shifted 3-8 m) or cut to reach 16 / 64 / 128 agents; a synthetic map if the data is
absent. Each configuration runs in a fresh subprocess so that its peak RSS is its own.
Reference (CAT-K, same CPU, 2 threads): about 1,200 agent-token-steps/s.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

CATK_RATE = 1200.0  # agent-token-steps/s, reference measurement on this machine
CATK_SCENE_S = 17.0  # CAT-K median wall seconds per real scene (32 rollouts x 16 steps, 2 threads)
SCENE = "smart_1c83f56236e33b4.tfrecord"  # 58 simulated agents, 3202 map segments


def _inputs(num_agents: int, vocab):
    from grbo.model.inputs import build_inputs

    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd" / SCENE
    if not path.is_file():
        return _synthetic_inputs(num_agents, vocab), "synthetic"
    from grbo.data.womd import read_scenarios

    scn = next(iter(read_scenarios(path)))
    inp = build_inputs(scn, vocab)
    sim = torch.nonzero(inp.sim_mask[0]).flatten()
    reps = (num_agents + len(sim) - 1) // len(sim)
    idx = sim.repeat(reps)[:num_agents]
    out = inp.take_agents(idx.unsqueeze(0))
    gen = torch.Generator().manual_seed(0)
    shift = (torch.rand(num_agents, 2, generator=gen) * 5 + 3) * (torch.arange(num_agents) >= len(sim)).unsqueeze(-1)
    import dataclasses

    return dataclasses.replace(out, pose=out.pose + torch.cat([shift, torch.zeros(num_agents, 1)], -1)[None, :, None],
                               agent_mask=torch.ones_like(out.agent_mask)), f"{SCENE} (agents copied/cut)"


def _synthetic_inputs(num_agents: int, vocab):
    import math

    from grbo.constants import NUM_TOKEN_SLOTS
    from grbo.model.inputs import PolicyInputs
    from grbo.sim.rollout import advance

    g = torch.Generator().manual_seed(0)
    a, s = num_agents, 3000
    ttype = torch.zeros(1, a, dtype=torch.long)
    token = torch.randint(0, vocab.size, (1, a, NUM_TOKEN_SLOTS), generator=g)
    pose = torch.cat([(torch.rand(1, a, 2, generator=g) - 0.5) * 120, torch.rand(1, a, 1, generator=g) * math.pi], -1)
    poses = []
    for i in range(NUM_TOKEN_SLOTS):
        pose = advance(pose, ttype, token[:, :, i], vocab.traj)[..., -1, :]
        poses.append(pose)
    pose = torch.stack(poses, 2)
    ones = torch.ones(1, a, dtype=torch.bool)
    return PolicyInputs(
        token=token, valid=torch.ones(1, a, NUM_TOKEN_SLOTS, dtype=torch.bool), pose=pose, gt_pose=pose,
        gt_valid=torch.ones(1, a, NUM_TOKEN_SLOTS, dtype=torch.bool), ttype=ttype, kind=ttype.clone(),
        size=torch.tensor([4.5, 2.0, 1.6]).expand(1, a, 3), agent_mask=ones, sim_mask=ones, goal=pose[:, :, -1, :2],
        goal_valid=ones, map_xy=(torch.rand(1, s, 2, generator=g) - 0.5) * 160,
        map_heading=torch.rand(1, s, generator=g),
        map_shape=torch.zeros(1, s, 11, 2), map_point_type=torch.zeros(1, s, dtype=torch.long),
        map_polygon=torch.zeros(1, s, dtype=torch.long), map_light=torch.zeros(1, s, dtype=torch.long),
        map_valid=torch.ones(1, s, dtype=torch.bool), origin=torch.zeros(1, 3))


def _uncached_rollout(policy, inp, group_size: int, gen, k: int) -> None:
    """Baseline without a KV cache: every step re-runs the teacher-forced decoder over the whole
    prefix (map still encoded once)."""
    import dataclasses

    from grbo.sampling.top_k import top_k
    from grbo.sim.rollout import advance

    full = inp.repeat_interleave(group_size)
    map_enc = policy.encode_map(inp)
    token, pose = full.token.clone(), full.pose.clone()
    for s in range(2, 18):
        cur = dataclasses.replace(full, token=token, pose=pose).slots(s)
        logits = policy(cur, map_enc, group_size)[:, :, -1]
        ids = top_k(logits.reshape(-1, logits.shape[-1]), None, gen, k=k).reshape(logits.shape[:2])
        token[:, :, s] = ids
        pose[:, :, s] = advance(pose[:, :, s - 1], full.ttype, ids, policy.vocab.traj)[..., -1, :]


def run_one(num_agents: int, rollouts: int, mode: str, threads: int, precision: str = "fp32") -> dict:
    """One configuration in this process -> timings and peak RSS."""
    torch.set_num_threads(threads)
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.sim.rollout import RolloutEngine
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.default()
    torch.manual_seed(0)
    policy = SmartPolicy(ModelConfig.preset("nano"), vocab).eval()
    inp, source = _inputs(num_agents, vocab)
    gen = torch.Generator().manual_seed(0)
    engine = RolloutEngine(precision=precision)
    with torch.no_grad():
        engine.rollout(policy, None, "top_k", 1, inputs=inp, gen=gen, k=48)  # warm-up
        prof = cProfile.Profile(timer=time.process_time) if mode == "profile" else None
        wall, cpu = time.perf_counter(), time.process_time()
        if prof:
            prof.enable()
        if mode == "uncached":
            _uncached_rollout(policy, inp, rollouts, gen, 48)
        else:
            engine.rollout(policy, None, "top_k", rollouts, inputs=inp, gen=gen, k=48)
        if prof:
            prof.disable()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    steps = rollouts * num_agents * 16
    out = {"agents": num_agents, "rollouts": rollouts, "mode": mode, "threads": threads, "precision": precision,
           "scene": source,
           "map_segments": int(inp.map_valid.sum()), "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
           "agent_token_steps_per_s": round(steps / wall, 1),
           "agent_token_steps_per_cpu_s": round(steps / cpu, 1),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    if prof:
        out["time_share"] = _shares(prof, cpu)
    return out


def run_real(threads: int, precision: str, limit: int = 0, table: int | None = None, scores: bool = False) -> dict:
    """32 rollouts x 16 steps of every real scene (``../shared/data/womd``), as CAT-K's reference
    measurement: per-scene wall and CPU seconds, median over the scenes (``table``: the engine's
    edge lookup tables, -1 = verified, 0 = exact, None = the engine's default). ``scores``: also
    compute log-probs and entropies (off, as ``grbo rollout`` and WOSAC need trajectories only)."""
    import statistics

    torch.set_num_threads(threads)
    from grbo.data.womd import read_scenarios
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.sim.rollout import RolloutEngine
    from grbo.tokens.vocab import MotionVocab

    files = sorted((Path(__file__).resolve().parents[2] / "shared" / "data" / "womd").glob("*.tfrecord"))
    files = files[:limit] if limit else files
    if not files:
        return {}
    torch.manual_seed(0)
    policy = SmartPolicy(ModelConfig.preset("nano"), MotionVocab.default()).eval()
    kw = {} if table is None else {"edge_table_size": table}
    engine = RolloutEngine(precision=precision, scores=scores, **kw)
    rows = []
    with torch.no_grad():
        for i, f in enumerate(files):
            scn = next(iter(read_scenarios(f)))
            if i == 0:
                engine.rollout(policy, scn, "top_k", 1, gen=torch.Generator().manual_seed(0), k=48)  # warm-up
            wall, cpu = time.perf_counter(), time.process_time()
            engine.rollout(policy, scn, "top_k", 32, gen=torch.Generator().manual_seed(0), k=48)
            rows.append({"scene": f.name, "sim_agents": int(scn.agents.sim_mask.sum()),
                         "wall_s": round(time.perf_counter() - wall, 3), "cpu_s": round(time.process_time() - cpu, 3)})
    return {"threads": threads, "precision": precision, "edge_table": table, "scores": scores, "scenes": len(rows),
            "median_wall_s": statistics.median(r["wall_s"] for r in rows),
            "median_cpu_s": statistics.median(r["cpu_s"] for r in rows), "per_scene": rows,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def nano_checkpoint(work: Path) -> Path:
    """A nano checkpoint with random weights (seed 0) and the default vocabulary, written into ``work``."""
    from grbo.model.checkpoint import save_checkpoint
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.tokens.vocab import MotionVocab

    vocab = MotionVocab.default()
    torch.manual_seed(0)
    return save_checkpoint(work / "nano.pt", SmartPolicy(ModelConfig.preset("nano"), vocab), vocab)


def real_scene_steps(data: Path) -> tuple[list[Path], int]:
    """The real scenes' files and their agent-token-steps for 32 rollouts x 16 token steps."""
    from grbo.data.womd import read_scenarios

    files = sorted(data.glob("*.tfrecord"))
    if not files:
        raise SystemExit(f"no scenes in {data}")
    return files, sum(32 * 16 * int(next(iter(read_scenarios(f))).agents.sim_mask.sum()) for f in files)


def time_rollout_command(ckpt: Path, data: Path, workers: int, threads: int, out: Path) -> float:
    """Wall seconds of ``grbo rollout`` over ``data`` (32 rollouts, CPU), timed whole."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    cmd = [sys.executable, "-m", "grbo", "rollout", "--checkpoint", str(ckpt), "--data", str(data),
           "--rollouts", "32", "--device", "cpu", "--workers", str(workers), "--out", str(out)]
    wall = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    return time.perf_counter() - wall


def workers_compare(out: Path, rounds: int = 2) -> None:
    """Throughput of the product command over every real scene (32 rollouts x 16 steps, nano, random
    weights, fp32): ``grbo rollout --workers 1`` (one process, 2 threads) against ``--workers 2``
    (two processes over the scenes, one thread each), alternating, each timed whole (process start,
    policy load, reading, writing). -> bench_rollout_workers.{json,md}."""
    import tempfile

    from grbo.fsutil import atomic_write_json, atomic_write_text

    data = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
    files, steps = real_scene_steps(data)
    work = Path(tempfile.mkdtemp(prefix="bench_workers_"))
    ckpt = nano_checkpoint(work)
    runs: list[dict] = []
    for r in range(rounds):
        for workers, threads in ((1, 2), (2, 1)):
            wall = time_rollout_command(ckpt, data, workers, threads, work / f"o{r}{workers}")
            runs.append({"round": r, "workers": workers, "threads_per_process": threads, "wall_s": round(wall, 2),
                         "s_per_scene": round(wall / len(files), 3),
                         "agent_token_steps_per_s": round(steps / wall, 1)})
    best = {w: min(x["wall_s"] for x in runs if x["workers"] == w) for w in (1, 2)}
    res = {"scenes": len(files), "agent_token_steps": steps, "cpu": _cpu_name(), "runs": runs,
           "best_wall_s": best, "workers_speedup": round(best[1] / best[2], 2),
           "vs_catk": {w: round(steps / best[w] / CATK_RATE, 2) for w in (1, 2)}}
    atomic_write_json(out / "bench_rollout_workers.json", res)
    lines = ["# `grbo rollout` throughput over the real scenes", "",
             f"{len(files)} WOMD scenes, 32 rollouts x 16 token steps, nano (random weights), fp32, CPU {res['cpu']}; "
             "whole command timed (process start, policy load, reading and writing included).", "",
             "| round | processes x threads | wall s | s per scene | agent-token-steps/s |", "|---|---|---|---|---|"]
    lines += [f"| {x['round']} | {x['workers']} x {x['threads_per_process']} | {x['wall_s']} | {x['s_per_scene']} | "
              f"{x['agent_token_steps_per_s']} |" for x in runs]
    lines += ["", f"Best of each: 2 x 1 is {res['workers_speedup']}x 1 x 2; vs CAT-K's ~{CATK_RATE:.0f} "
              f"agent-token-steps/s: {res['vs_catk'][1]}x (1 x 2), {res['vs_catk'][2]}x (2 x 1)."]
    atomic_write_text(out / "bench_rollout_workers.md", "\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)


def _shares(prof: cProfile.Profile, total: float) -> dict[str, float]:
    """Share of CPU time in the main parts of a decoding step."""
    stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    parts = {"fourier_edge_embeddings": ("embed.py", "forward"), "attention_layers": ("packed.py", "attend"),
             "neighbour_search": ("attention.py", "radius_neighbors"),
             "grid_neighbour_search": ("grid.py", "grid_radius_neighbors"), "gathers": ("attention.py", "gather_rows"),
             "sampling": ("top_k.py", "top_k"), "map_encoder": ("policy.py", "encode_map")}
    out = {}
    for name, (file, func) in parts.items():
        cum = sum(v[3] for k, v in stats.items() if k[0].endswith(file) and k[2] == func)
        out[name] = round(cum / total, 3)
    return out


def _subprocess(args: list[str]) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=args[args.index("--threads") + 1])
    res = subprocess.run([sys.executable, __file__, "--one", *args], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="8 rollouts instead of 32")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--agents", type=int, default=64, help=argparse.SUPPRESS)
    ap.add_argument("--rollouts", type=int, default=32, help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="cached", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    ap.add_argument("--real", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--table", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--real-only", action="store_true", help="only the real-scene runs (CAT-K's setting)")
    ap.add_argument("--workers-compare", action="store_true",
                    help="throughput of `grbo rollout` over the real scenes: 1 process x 2 threads vs 2 x 1")
    args = ap.parse_args()
    if args.real:
        print(json.dumps(run_real(args.threads, args.precision, table=args.table)))
        return
    if args.workers_compare:
        return workers_compare(Path(args.out))
    if args.one:
        print(json.dumps(run_one(args.agents, args.rollouts, args.mode, args.threads, args.precision)))
        return
    g = 8 if args.quick else 32
    t = str(args.threads)
    result: dict = {
        "model": "nano (random weights)", "torch_threads": args.threads, "device": "cpu", "cpu": _cpu_name(),
        "precisions": list(_precisions()),
        "gpu": "none lent to this task", "catk_reference_agent_token_steps_per_s": CATK_RATE,
        "rollout": [], "speedup_vs_catk": {},
    }
    out = Path(args.out)
    stem = "bench_rollout_real" if args.real_only else "bench_rollout"
    result["real_scenes"] = []
    if args.real_only:
        return _real_scenes(result, out, t, stem)
    for a in (16, 64, 128):  # results are written after every run (a killed run keeps its figures)
        for prec in _precisions():  # side by side, same scene and seed
            r = _subprocess(["--agents", str(a), "--rollouts", str(g), "--mode", "cached", "--threads", t,
                             "--precision", prec])
            r["load_average_after"] = os.getloadavg()[0]
            result["rollout"].append(r)
            result["speedup_vs_catk"][f"{a} {prec}"] = round(r["agent_token_steps_per_s"] / CATK_RATE, 2)
            _write(out, result, stem)
    _real_scenes(result, out, t, stem)
    kv_cached = _subprocess(["--agents", "64", "--rollouts", "2", "--mode", "cached", "--threads", t])
    kv_uncached = _subprocess(["--agents", "64", "--rollouts", "2", "--mode", "uncached", "--threads", t])
    result["kv_cache"] = {"cached_wall_s": kv_cached["wall_s"], "uncached_wall_s": kv_uncached["wall_s"],
                          "cached_cpu_s": kv_cached["cpu_s"], "uncached_cpu_s": kv_uncached["cpu_s"],
                          "speedup_wall": round(kv_uncached["wall_s"] / kv_cached["wall_s"], 2),
                          "speedup_cpu": round(kv_uncached["cpu_s"] / kv_cached["cpu_s"], 2),
                          "setting": "64 agents, 2 rollouts, 16 steps; uncached = teacher-forced prefix each step"}
    _write(out, result, stem)
    profile = _subprocess(["--agents", "64", "--rollouts", "4", "--mode", "profile", "--threads", t])
    result["time_share_64_agents"] = profile["time_share"]
    _write(out, result, stem)


def _real_scenes(result: dict, out: Path, threads: str, stem: str) -> None:
    """CAT-K's own setting: every real scene, 32 rollouts x 16 steps, with the engine's default
    verified edge tables (-1) and with exact edge embeddings (0), in fp32 and (where the CPU has
    native bfloat16) bf16, side by side."""
    for prec in _precisions():
        for table in (-1, 0):
            r = _subprocess(["--real", "--threads", threads, "--precision", prec, "--table", str(table)])
            if r:
                r["load_average_after"] = os.getloadavg()[0]
                r["speedup_vs_catk_median"] = round(CATK_SCENE_S / r["median_wall_s"], 2)
                result["real_scenes"].append(r)
                _write(out, result, stem)


def _precisions() -> tuple[str, ...]:
    """fp32, plus bf16 where the CPU runs it natively (elsewhere torch emulates it, ~9x slower)."""
    from grbo.hardware import cpu_has_fast_bf16

    return ("fp32", "bf16") if cpu_has_fast_bf16() else ("fp32",)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _write(out: Path, result: dict, stem: str = "bench_rollout") -> None:
    from grbo.fsutil import atomic_write_json, atomic_write_text

    atomic_write_json(out / f"{stem}.json", result)
    lines = ["# bench_rollout", "", f"nano, {result['torch_threads']} torch threads, CPU {result.get('cpu', '?')}", "",
             "| agents | precision | rollouts | wall s | cpu s | agent-token-steps/s (wall) | per cpu-s | x CAT-K | "
             "peak RSS MB | load avg |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rollout"]:
        prec = r.get("precision", "fp32")
        speedup = result["speedup_vs_catk"][f"{r['agents']} {prec}"]
        lines.append(f"| {r['agents']} | {prec} | {r['rollouts']} | {r['wall_s']} | {r['cpu_s']} | "
                     f"{r['agent_token_steps_per_s']} | {r['agent_token_steps_per_cpu_s']} | {speedup} | "
                     f"{r['peak_rss_mb']} | {r['load_average_after']:.1f} |")
    for r in result.get("real_scenes", []):
        t = r.get("edge_table", 0)
        tables = (", the engine's default edge embeddings" if t is None else ", verified edge tables" if t == -1
                  else f", edge tables {t}" if t else ", exact edge embeddings")
        lines += ["", f"Real scenes ({r['scenes']} WOMD scenes, 32 rollouts x 16 steps, {r['threads']} threads, "
                  f"{r['precision']}{tables}): median {r['median_wall_s']:.2f} s wall, "
                  f"{r['median_cpu_s']:.2f} s CPU per scene "
                  f"(CAT-K: {CATK_SCENE_S:.0f} s wall -> x{r['speedup_vs_catk_median']}); "
                  f"load average {r['load_average_after']:.1f}"]
    if "kv_cache" in result:
        kv = result["kv_cache"]
        lines += ["", f"KV cache: {kv['cached_wall_s']} s cached vs {kv['uncached_wall_s']} s recomputed "
                  f"(wall {kv['speedup_wall']}x, cpu {kv['speedup_cpu']}x; {kv['setting']})"]
    if "time_share_64_agents" in result:
        lines += ["", f"CPU time shares (64 agents): {result['time_share_64_agents']}"]
    atomic_write_text(out / f"{stem}.md", "\n".join(lines) + "\n")
    print("\n".join(lines), flush=True)


if __name__ == "__main__":
    main()
