"""How fast this CPU is against the one the issue's CAT-K figures were measured on, from the same code.

    .venv/bin/python benchmarks/calibrate_cpu.py --out benchmarks/results [--rounds 2] [--skip train]

The CAT-K reference of issue 3 (17 s per real scene for 32 rollouts x 16 token steps, ~1,200
agent-token-steps/s, 2 threads; nano pre-training 0.5 scenes/s at 6.7 GB) was measured on the
development machine of the day the issue was filed, an Intel Xeon with AMX. CAT-K itself cannot run
here (it needs the compiled torch_cluster / torch_scatter extensions and its sources are not
reachable), but grbo's own code of that day was measured on that Xeon too and its figures are in
git. This script runs that very code on this CPU, each from a temporary `git worktree`:

- rollouts: commit ``b6013e7``'s ``bench_rollout.py --real --threads 1 --precision fp32`` (the 17
  real scenes, 32 x 16 rollouts each) against the per-scene wall seconds that commit recorded on the
  idle Xeon (load 1.0). The factor is the median over scenes of this CPU's seconds / the Xeon's.
- pre-training: commit ``c430362``'s ``bench_train.py --models nano --precision fp32 --threads 2
  --steps 4 --warmup 2`` against the step throughputs it recorded (the same four batches, step by
  step). Other jobs shared the Xeon during that run (load 3.7), so the Xeon was at least this much
  faster: the factor is a lower bound.
- training steps, measured quietly: commit ``8891aaf``'s GRBO iteration bench (``bench_posttrain.py
  --scenes 2``, 1 thread, idle Xeon at load 1.0); the factor is the smaller of its two forward +
  backward phases' ratios. Pre-training is scaled by it (or by the lower bound above, if larger).

It then measures this checkout in the same run: ``grbo rollout --workers 2`` over the 17 scenes
(timed whole, ``--rounds`` times) and nano pre-training (``bench_train.py``, fp32, 2 threads), and
sets both against the issue's CAT-K figures as given and scaled by the factors. The factors assume
that CAT-K (PyTorch as well, with per-edge Fourier MLPs like grbo's code of that day) slows down on
this CPU as that code does. Needs the repository's history (a full clone) and ``../shared/data/womd``.
Writes ``calibrate_cpu.json`` and ``calibrate_cpu.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout  # noqa: E402  (sibling script)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
ROLLOUT_REV, TRAIN_REV, STEP_REV = "b6013e7", "c430362", "8891aaf"  # the Xeon's recorded figures
CATK = {"scene_s": 17.0, "agent_token_steps_per_s": 1200.0, "nano_scenes_per_s": 0.5, "nano_peak_gb": 6.7}
TARGET = {"rollout": 10.0, "train": 3.0, "train_memory": 1 / 3}


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout


def _recorded(rev: str, path: str) -> dict:
    return json.loads(_git("show", f"{rev}:{path}"))


def _worktree(rev: str, root: Path) -> Path:
    """A detached checkout of ``rev`` under ``root``, with ``root/shared`` pointing at the shared data
    (the old benches look for it two levels above their script)."""
    try:
        _git("cat-file", "-e", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError as err:
        msg = f"commit {rev} is not in {REPO}: calibration needs the full history (git fetch --unshallow)"
        raise SystemExit(msg) from err
    wt = root / rev
    _git("worktree", "add", "--detach", "--force", str(wt), rev)
    if not (root / "shared").exists():
        (root / "shared").symlink_to(SHARED.resolve())
    return wt


def _run_in(tree: Path, script: str, *args: str, threads: int | None = None) -> str:
    """Run ``tree/benchmarks/<script> args`` from ``tree`` with ``tree`` first on PYTHONPATH (so that it
    imports that checkout's grbo, not the venv's) -> its stdout."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, str(tree / "benchmarks" / script), *args]
    return subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=tree).stdout


def rollout_factor(root: Path) -> dict:
    """This CPU's seconds per real scene / the Xeon's, for commit ROLLOUT_REV's code (1 thread, fp32)."""
    ref = next(r for r in _recorded(ROLLOUT_REV, "benchmarks/results/bench_rollout.json")["real_scenes"]
               if r["precision"] == "fp32")
    wt = _worktree(ROLLOUT_REV, root)
    out = _run_in(wt, "bench_rollout.py", "--real", "--threads", "1", "--precision", "fp32", threads=1)
    now = json.loads(out.strip().splitlines()[-1])
    xeon = {r["scene"]: r["wall_s"] for r in ref["per_scene"]}
    ratios = {r["scene"]: round(r["wall_s"] / xeon[r["scene"]], 3) for r in now["per_scene"] if r["scene"] in xeon}
    return {"rev": ROLLOUT_REV, "setting": "17 real scenes, 32 x 16 rollouts, 1 thread, fp32, that commit's code",
            "xeon_median_s": ref["median_wall_s"], "here_median_s": now["median_wall_s"],
            "per_scene_ratio": ratios, "factor": round(statistics.median(ratios.values()), 3),
            "range": [min(ratios.values()), max(ratios.values())]}


def _bench_train(tree: Path, out: Path, steps: int) -> dict:
    _run_in(tree, "bench_train.py", "--out", str(out), "--models", "nano", "--precision", "fp32", "--threads", "2",
            "--steps", str(steps), "--warmup", "2")
    res = json.loads((out / "bench_train.json").read_text())["results"]
    return next(r for r in res if r.get("variant", "current") == "current" and r["precision"] == "fp32")


def train_factor(root: Path) -> dict:
    """The Xeon's step throughput / this CPU's, step by step, for commit TRAIN_REV's nano pre-training
    (a lower bound: the Xeon's run shared its cores)."""
    ref = next(r for r in _recorded(TRAIN_REV, "benchmarks/results/bench_train.json")["results"]
               if r.get("variant") == "current" and r["precision"] == "fp32")
    wt = _worktree(TRAIN_REV, root)
    now = _bench_train(wt, root / "train_old", steps=4)
    ratios = [round(x / h, 3) for x, h in zip(ref["scenes_per_s_all"], now["scenes_per_s_all"])]
    return {"rev": TRAIN_REV, "setting": "nano, 4-scene real batches, 2 threads, fp32, 4 steps after 2 warm-up",
            "xeon_scenes_per_s": round(ref["scenes_per_s"], 3), "xeon_load": ref["load_average_1min_start"],
            "here_scenes_per_s": round(now["scenes_per_s"], 3), "per_step_ratio": ratios,
            "factor_lower_bound": round(statistics.median(ratios), 3)}


def step_factor(root: Path) -> dict:
    """This CPU's seconds / the Xeon's for the forward + backward phase of commit STEP_REV's GRBO iteration
    bench (nano, 2 synthetic scenes x 8 rollouts, 1 thread, measured on the idle Xeon at load 1.0): the
    quiet measure of a training step's CPU factor. The bench runs unmodified (its emulated bf16 variant
    makes it slow on CPUs without native bfloat16)."""
    ref = _recorded(STEP_REV, "benchmarks/results/bench_posttrain.json")
    wt = _worktree(STEP_REV, root)
    out = root / "posttrain_old"
    _run_in(wt, "bench_posttrain.py", "--out", str(out), "--scenes", "2", "--device", "cpu", threads=1)
    now = json.loads((out / "bench_posttrain.json").read_text())
    variants = [v for v in ref["variants"] if "fp32" in v]
    phases = ("forward_backward_s", "rollout_s", "iteration_s")
    ratios = {f"{v}: {k}": round(now["variants"][v][k] / ref["variants"][v][k], 3) for v in variants for k in phases}
    fb = [ratios[f"{v}: forward_backward_s"] for v in variants]
    return {"rev": STEP_REV, "setting": "GRBO iteration bench, nano, 2 synthetic scenes x 8 rollouts, 1 thread",
            "xeon_load": ref["load_average"], "here_load": now["load_average"], "ratios": ratios,
            "factor": min(fb)}


def current_rollouts(root: Path, rounds: int) -> dict:
    """This checkout's ``grbo rollout --workers 2`` over the real scenes, timed whole."""
    data = SHARED / "data" / "womd"
    files, steps = bench_rollout.real_scene_steps(data)
    ckpt = bench_rollout.nano_checkpoint(root)
    walls = [round(bench_rollout.time_rollout_command(ckpt, data, 2, 1, root / f"rollout{r}"), 2)
             for r in range(rounds)]
    return {"command": "grbo rollout --workers 2 (1 thread each), 32 rollouts, fp32", "scenes": len(files),
            "agent_token_steps": steps, "wall_s": walls,
            "agent_token_steps_per_s": [round(steps / w, 1) for w in walls]}


def current_train(root: Path) -> dict:
    r = _bench_train(REPO, root / "train_now", steps=8)
    return {"setting": "bench_train.py --models nano --precision fp32 --threads 2 --steps 8 --warmup 2",
            "scenes_per_s": round(r["scenes_per_s"], 3), "peak_rss_gb": round(r["peak_rss_gb"], 2)}


def cpu_description() -> str:
    """The CPU's model name with its family / model numbers and vector extensions (Linux)."""
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        return bench_rollout._cpu_name()
    flags = set(info.get("flags", "").split())
    ext = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return (f"{info.get('model name', '?')} (family {info.get('cpu family', '?')}, model {info.get('model', '?')}, "
            f"{os.cpu_count()} vCPUs, {' '.join(ext) or 'no AVX2'})")


def summarise(res: dict) -> list[str]:
    """Fill ``res['verdict']`` and return the report's lines."""
    cpu = cpu_description()
    lines = ["# CPU calibration against the issue's CAT-K figures", "",
             f"This CPU: {cpu}. Reference machine: the Intel Xeon (AMX) of the issue's day, where grbo's code of "
             "that day was measured as well; CAT-K's figures scaled by how much slower that code runs here.", ""]
    verdict: dict = {}
    if "rollout_factor" in res:
        f = res["rollout_factor"]
        lines.append(f"Rollouts, commit {f['rev']} ({f['setting']}): median {f['here_median_s']:.2f} s per scene here "
                     f"against {f['xeon_median_s']:.2f} s on the Xeon; factor {f['factor']:.2f} "
                     f"(per scene {f['range'][0]:.2f}-{f['range'][1]:.2f}).")
        if "rollouts" in res:
            rate = CATK["agent_token_steps_per_s"] / f["factor"]
            rates = res["rollouts"]["agent_token_steps_per_s"]
            best = max(rates)
            verdict["rollout"] = {"catk_here_agent_token_steps_per_s": round(rate, 1),
                                  "x_catk_as_given": round(best / CATK["agent_token_steps_per_s"], 2),
                                  "x_catk_scaled": round(best / rate, 2),
                                  "x_catk_scaled_all": [round(x / rate, 2) for x in rates]}
            v = verdict["rollout"]
            lines.append(f"`grbo rollout --workers 2`: {res['rollouts']['wall_s']} s for "
                         f"{res['rollouts']['agent_token_steps']:,} agent-token-steps; best {best:,.0f} steps/s = "
                         f"{v['x_catk_as_given']}x CAT-K as given, {v['x_catk_scaled']}x CAT-K scaled to this CPU "
                         f"(~{rate:,.0f} steps/s; all runs {v['x_catk_scaled_all']}; target {TARGET['rollout']:.0f}x).")
    if "step_factor" in res:
        f = res["step_factor"]
        lines.append(f"Training steps, commit {f['rev']} ({f['setting']}, load {f['xeon_load']:.1f} there, "
                     f"{f['here_load']:.1f} here): this CPU's seconds / the Xeon's {f['ratios']}; factor "
                     f"{f['factor']:.2f} (the smaller forward + backward ratio).")
    if "train_factor" in res:
        f = res["train_factor"]
        lines.append(f"Pre-training, commit {f['rev']} ({f['setting']}): {f['here_scenes_per_s']} scenes/s here "
                     f"against {f['xeon_scenes_per_s']} on the Xeon at load {f['xeon_load']:.1f}; step by step "
                     f"{f['per_step_ratio']}, factor >= {f['factor_lower_bound']:.2f}.")
        if "train" in res:
            t = res["train"]
            factor = max(f["factor_lower_bound"], res.get("step_factor", {}).get("factor", 0.0))
            scaled = CATK["nano_scenes_per_s"] / factor
            verdict["train"] = {"catk_here_scenes_per_s": round(scaled, 3),
                                "x_catk_as_given": round(t["scenes_per_s"] / CATK["nano_scenes_per_s"], 2),
                                "x_catk_scaled": round(t["scenes_per_s"] / scaled, 2), "factor": factor,
                                "memory_ratio": round(t["peak_rss_gb"] / CATK["nano_peak_gb"], 2)}
            v = verdict["train"]
            lines.append(f"This checkout's nano pre-training: {t['scenes_per_s']} scenes/s at {t['peak_rss_gb']} GB = "
                         f"{v['x_catk_as_given']}x CAT-K as given, {v['x_catk_scaled']}x CAT-K scaled to this CPU "
                         f"(~{scaled:.3f} scenes/s here, factor {factor:.2f}) at {v['memory_ratio']}x its memory "
                         f"(target {TARGET['train']:.0f}x at <= 0.33x).")
    res["verdict"] = verdict
    res["cpu"] = cpu
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    p.add_argument("--rounds", type=int, default=2, help="timed `grbo rollout --workers 2` runs of this checkout")
    p.add_argument("--skip", nargs="*", default=[], choices=["rollout", "train"])
    args = p.parse_args()
    if not (SHARED / "data" / "womd").is_dir():
        raise SystemExit(f"{SHARED / 'data' / 'womd'} not found: the calibration runs on the real scenes")
    from grbo.fsutil import atomic_write_json, atomic_write_text

    out = Path(args.out)
    res: dict = {"catk_reference": CATK, "target": TARGET}
    root = Path(tempfile.mkdtemp(prefix="calibrate_cpu_"))
    lines: list[str] = []
    steps = [("rollout_factor", rollout_factor), ("rollouts", lambda r: current_rollouts(r, args.rounds)),
             ("step_factor", step_factor), ("train_factor", train_factor), ("train", current_train)]
    try:
        for key, fn in steps:  # the old code and this checkout back to back, rollouts then training
            if ("rollout" if key.startswith("rollout") else "train") in args.skip:
                continue
            print(f"{key} ...", flush=True)
            res[key] = fn(root)
            lines = summarise(res)
            atomic_write_json(out / "calibrate_cpu.json", res)
            atomic_write_text(out / "calibrate_cpu.md", "\n".join(lines) + "\n")
        print("\n".join(lines), flush=True)
    finally:
        for rev in (ROLLOUT_REV, TRAIN_REV, STEP_REV):
            if (root / rev).exists():
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(root / rev)],
                               capture_output=True)


if __name__ == "__main__":
    main()
