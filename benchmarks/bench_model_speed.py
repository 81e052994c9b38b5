"""SmartPolicy speed benchmark: closed-loop rollouts (32 rollouts x 16 token steps, top-k 48, one
synthetic scene ``grbo.data.synth.generate(1, 7)``) and a teacher-forced forward + backward of a
4-scene synthetic batch (``generate(4, 7)``), SMART-nano with seeded random weights, at 1 and 2
intra-op threads.

    .venv/bin/python benchmarks/bench_model_speed.py --out benchmarks/results [--baseline DIR]
        [--threads 1,2] [--table 1024] [--passive] [--tag _2threads]

``--baseline DIR`` names a directory holding an older copy of the ``grbo`` package (e.g. a copy
of the tree before an optimisation): every measurement is then run for it too, side by side in
the same invocation, and the logits of both versions on the same weights are compared. Each
(version, threads) pair runs in a fresh subprocess. The machine load (``os.getloadavg``) is
recorded, since other jobs on a shared CPU change the numbers. ``--table N`` adds a run with
``ModelConfig.edge_table_size=N``; ``--passive`` one with ``OMP_WAIT_POLICY=PASSIVE`` (idle
OpenMP threads sleep rather than spin: on a loaded CPU, spinning threads cost several times over).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(args: argparse.Namespace) -> None:
    """Run in a subprocess: the package is imported from ``args.root``."""
    sys.path.insert(0, args.root)
    import torch

    torch.set_num_threads(int(args.threads))
    import grbo
    from grbo.data.scenario import collate
    from grbo.data.synth import generate
    from grbo.model.config import ModelConfig
    from grbo.model.policy import SmartPolicy
    from grbo.sim.rollout import RolloutEngine
    from grbo.tokens.vocab import MotionVocab
    from grbo.train.losses import next_token_loss

    assert str(Path(grbo.__file__).resolve()).startswith(str(Path(args.root).resolve())), grbo.__file__
    torch.manual_seed(0)
    vocab = MotionVocab.default()
    extra = {"edge_table_size": args.table} if args.table else {}
    policy = SmartPolicy(ModelConfig.preset("nano", vocab_size=vocab.size, **extra), vocab)
    res: dict = {"threads": torch.get_num_threads(), "root": args.root}
    scn = next(iter(generate(1, 7)))
    batch = collate(list(generate(4, 7)))
    inp = policy.prepare(batch)
    # reference logits (eval mode, no dropout) for the cross-version comparison
    policy.eval()
    with torch.no_grad():
        torch.save(policy(inp)[:, :, :, :256].clone(), args.logits)
    engine = RolloutEngine()
    times = []
    for rep in range(args.repeats):
        t0 = time.perf_counter()
        with torch.no_grad():
            out = engine.rollout(policy, scn, "top_k", 32, gen=torch.Generator().manual_seed(rep), k=48)
        times.append(time.perf_counter() - t0)
    agents = int(out.inputs.sim_mask.sum()) if hasattr(out.inputs, "sim_mask") else 0
    num_agents = out.inputs.num_agents
    res["rollout_s"] = min(times)
    res["rollout_agents"] = num_agents
    res["rollout_sim_agents"] = agents
    res["agent_token_steps_per_s"] = 32 * 16 * num_agents / min(times)
    policy.train()
    fb = []
    for _ in range(args.repeats + 1):
        t0 = time.perf_counter()
        logits = policy(inp)
        loss = next_token_loss(logits, inp.token, inp.valid, inp.sim_mask).loss
        loss.backward()
        policy.zero_grad(set_to_none=True)
        fb.append(time.perf_counter() - t0)
    res["fwd_bwd_s"] = min(fb[1:])  # first run warms up allocator / caches
    res["batch_agents"] = int(inp.num_agents) * int(inp.num_scenes)
    print("RESULT " + json.dumps(res))


def run_one(root: str, threads: int, repeats: int, logits: Path, table: int = 0, passive: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--root", root, "--threads", str(threads),
           "--repeats", str(repeats), "--logits", str(logits), "--table", str(table)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    if passive:  # idle OpenMP threads sleep instead of spinning (helps on a shared, loaded CPU)
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    load0 = os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed ({root}, {threads} threads):\n{proc.stderr[-4000:]}")
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    res = json.loads(line[len("RESULT "):])
    res["load_before"], res["load_after"] = load0, os.getloadavg()[0]
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    p.add_argument("--baseline", help="directory with an older copy of the grbo package")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--table", type=int, default=0, help="also run current with this edge_table_size")
    p.add_argument("--passive", action="store_true", help="also run current with OMP_WAIT_POLICY=PASSIVE")
    p.add_argument("--tag", default="", help="suffix of the result file names")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--root", default=str(REPO), help=argparse.SUPPRESS)
    p.add_argument("--logits", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        return worker(args)
    versions = {"current": (str(REPO), 0, False)}
    if args.baseline:
        versions = {"baseline": (args.baseline, 0, False), **versions}
    if args.table:
        versions[f"current, edge_table_size={args.table}"] = (str(REPO), args.table, False)
    if args.passive:
        versions["current, OMP_WAIT_POLICY=PASSIVE"] = (str(REPO), 0, True)
    rows, diff = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for threads in [int(t) for t in args.threads.split(",")]:
            for i, (name, (root, table, passive)) in enumerate(versions.items()):
                res = run_one(root, threads, args.repeats, Path(tmp) / f"{i}.pt", table, passive)
                res["version"] = name
                rows.append(res)
                print(json.dumps(res), flush=True)
        import torch

        names = list(versions)
        for i, name in enumerate(names):
            if name != "current":
                a, b = torch.load(Path(tmp) / f"{i}.pt"), torch.load(Path(tmp) / f"{names.index('current')}.pt")
                diff[name] = float((a - b).abs().max())
    write(args.out, rows, diff, args.tag)


def write(out: Path, rows: list[dict], diff: dict[str, float], tag: str = "") -> None:
    sys.path.insert(0, str(REPO))
    from grbo.fsutil import atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    payload = {"rows": rows, "max_abs_logit_diff_vs_current": diff}
    atomic_write_text(out / f"bench_model_speed{tag}.json", json.dumps(payload, indent=2))
    lines = ["# SmartPolicy speed (nano, random weights)", "",
             "Rollout: 32 rollouts x 16 steps, top-k 48, `generate(1, 7)`; fwd+bwd: teacher-forced "
             "NTP loss of `generate(4, 7)`. Load average = 1-min load before/after each run (2-core CPU).", "",
             "| version | threads | rollout s | agent-token-steps/s | fwd+bwd s | load |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['version']} | {r['threads']} | {r['rollout_s']:.2f} | "
                     f"{r['agent_token_steps_per_s']:,.0f} | {r['fwd_bwd_s']:.2f} | "
                     f"{r['load_before']:.1f}/{r['load_after']:.1f} |")
    by = {(r["version"], r["threads"]): r for r in rows}
    for t in sorted({r["threads"] for r in rows}):
        if ("baseline", t) in by and ("current", t) in by:
            b, c = by[("baseline", t)], by[("current", t)]
            lines.append(f"\n{t} thread(s), baseline / current: rollout x{b['rollout_s'] / c['rollout_s']:.2f}, "
                         f"fwd+bwd x{b['fwd_bwd_s'] / c['fwd_bwd_s']:.2f}")
    lines.append("\nMax |logit difference| vs current (same seeded weights, eval, first 256 logits of "
                 "`generate(4, 7)` teacher-forced):")
    lines += [f"- {name}: {d:.2e}" for name, d in diff.items()]
    atomic_write_text(out / f"bench_model_speed{tag}.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
