"""Two checkouts side by side on this machine: real-scene rollouts and pre-training steps.

    .venv/bin/python benchmarks/compare_checkouts.py --base ../grbo-old --out benchmarks/results/compare \
        [--rollout-tables -1,0] [--train-tables -1,0] [--rounds 2] [--threads 2]

``--base`` is another checkout of grbo (e.g. ``git worktree add ../grbo-old <rev>``); this tree is
"current". Each measurement runs in a fresh subprocess with the tree on ``PYTHONPATH``, and the
variants alternate (base, current, base, ...) so that a shared machine's drifting load hits both
alike. Rollouts: 32 rollouts x 16 steps (top-k 48) of every real scene in ``../shared/data/womd``,
per-scene wall and CPU seconds (median over the scenes). Pre-training: fwd + bwd + AdamW of nano on
the four fixed 4-scene real batches, CPU seconds per 16 scenes after one warm-up pass (CPU time
counts what the process ran, not the time the host's other guests took from it: on a shared VM it
repeats far better than wall time). ``*_tables`` are ``edge_table_size`` values for the current
tree (-1 verified tables, 0 exact); the base tree runs with its own default. Peak RSS per process.
Writes ``compare.json`` and ``compare.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "womd"


def rollout_worker(table: int | None, threads: int) -> dict:
    """32 x 16 rollouts of every real scene with this process's grbo (``bench_rollout.run_real``)."""
    from bench_rollout import run_real  # this script's folder is on sys.path

    res = run_real(threads, "fp32", table=table)
    res["peak_rss_gb"] = res.pop("peak_rss_mb") / 1024
    return res


def train_worker(table: int | None, vocab: str) -> dict:
    """Nano pre-training steps on 4 fixed real batches of 4 scenes: CPU seconds per 16 scenes."""
    import dataclasses
    import resource
    import time

    import torch

    from grbo.data.womd import read_scenarios
    from grbo.tokens.vocab import MotionVocab
    from grbo.train.config import PretrainConfig, load_config
    from grbo.train.data import collate_samples, prepare_sample
    from grbo.train.imitation import ImitationModule

    scenes = list(read_scenarios(str(SHARED)))
    cfg = load_config(PretrainConfig, REPO / "configs" / "train" / "pretrain_nano.yaml",
                      [f"vocab={vocab}", f"data.train=[{SHARED}]", "data.synthetic=null"])
    if table is not None:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, edge_table_size=table))
    gen = torch.Generator().manual_seed(0)
    batches = [collate_samples([prepare_sample(s, cfg.data, gen) for s in scenes[i:i + 4]]) for i in (0, 4, 8, 12)]
    torch.manual_seed(0)
    module = ImitationModule(cfg, MotionVocab.load(vocab)).train()
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4)
    passes, losses = [], []
    for r in range(3):  # one warm-up pass, two timed
        cpu = 0.0
        for b in batches:
            torch.manual_seed(r)
            c = time.process_time()
            loss = module.compute_loss(b).loss
            opt.zero_grad()
            loss.backward()
            opt.step()
            cpu += time.process_time() - c
            losses.append(round(float(loss), 4))
        passes.append(cpu)
    return {"cpu_s_per_16_scenes": min(passes[1:]), "passes_cpu_s": [round(p, 2) for p in passes],
            "losses": losses, "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def _run(tree: Path, kind: str, table: int | None, threads: int, vocab: str) -> dict:
    cmd = [sys.executable, __file__, "--worker", kind, "--table", "none" if table is None else str(table),
           "--vocab", vocab, "--threads", str(threads)]
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS=str(threads))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("COMPARE ")]
    if proc.returncode or not lines:
        raise SystemExit(f"{kind} worker in {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][8:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", help="another grbo checkout to compare with")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "compare"))
    p.add_argument("--rollout-tables", default="-1,0", help="edge_table_size values of this tree's rollouts")
    p.add_argument("--train-tables", default="-1,0", help="edge_table_size values of this tree's training")
    p.add_argument("--rounds", type=int, default=1, help="alternations of the whole set")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--skip", default="", help="comma list of parts to skip: rollout, train")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--table", default="none", help=argparse.SUPPRESS)
    p.add_argument("--vocab", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        import torch

        torch.set_num_threads(args.threads)
        table = None if args.table == "none" else int(args.table)
        res = rollout_worker(table, args.threads) if args.worker == "rollout" else train_worker(table, args.vocab)
        print("COMPARE " + json.dumps(res), flush=True)
        return
    if not args.base or not (Path(args.base) / "grbo" / "__init__.py").is_file():
        raise SystemExit(f"--base {args.base!r}: not a grbo checkout (no grbo/__init__.py there)")
    if not SHARED.is_dir():
        raise SystemExit(f"needs the real scenes in {SHARED}")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    vocab = Path(tempfile.gettempdir()) / "grbo_compare_vocab_real_2048.npz"  # from the real scenes: not a result
    if not vocab.is_file():
        from grbo.data.womd import read_scenarios
        from grbo.tokens.build import BuildConfig, build_vocab

        build_vocab(list(read_scenarios(str(SHARED))), BuildConfig(size=2048, fill_pool=50_000)).save(vocab)
    skip = set(filter(None, args.skip.split(",")))
    plan = []
    for kind, tables in (("rollout", args.rollout_tables), ("train", args.train_tables)):
        if kind not in skip:
            plan.append((kind, "base", Path(args.base).resolve(), None))
            plan += [(kind, f"current, edge_table_size={t}", REPO, int(t)) for t in tables.split(",") if t]
    rows = []
    for r in range(args.rounds):
        for kind, name, tree, table in plan:
            res = _run(tree, kind, table, args.threads, str(vocab))
            res.update(kind=kind, variant=name, round=r, load_average=os.getloadavg()[0])
            rows.append(res)
            print(f"{kind} {name}: {_figure(res)}", flush=True)
            _write(out, rows, args)


def _figure(r: dict) -> str:
    if r["kind"] == "rollout":
        return f"median {r['median_wall_s']:.2f} s wall, {r['median_cpu_s']:.2f} s CPU per scene"
    return f"{r['cpu_s_per_16_scenes']:.1f} CPU s per 16 scenes ({16 / r['cpu_s_per_16_scenes']:.3f} scenes per CPU s)"


def _write(out: Path, rows: list[dict], args: argparse.Namespace) -> None:
    from grbo.fsutil import atomic_write_json, atomic_write_text

    machine = platform.processor() or platform.machine()
    atomic_write_json(out / "compare.json", {"base": str(args.base), "threads": args.threads,
                                             "machine": machine, "rows": rows})
    lines = [f"# Side by side: {args.base} (base) vs this tree", "", f"{args.threads} threads, {machine}; "
             "rollouts: median per real scene of 32 x 16; training: nano fp32 CPU s per 16 real scenes", "",
             "| part | variant | round | figure | vs base (same round) | peak RSS GB | load |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        base = next((b for b in rows if b["kind"] == r["kind"] and b["round"] == r["round"] and b["variant"] == "base"),
                    None)
        key = "median_cpu_s" if r["kind"] == "rollout" else "cpu_s_per_16_scenes"
        ratio = f"{base[key] / r[key]:.2f}x" if base else ""
        lines.append(f"| {r['kind']} | {r['variant']} | {r['round']} | {_figure(r)} | {ratio} | "
                     f"{r['peak_rss_gb']:.2f} | {r['load_average']:.1f} |")
    atomic_write_text(out / "compare.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
