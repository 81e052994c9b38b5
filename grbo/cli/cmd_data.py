"""``grbo data``: prepare a scene cache, print statistics, inspect a file, write synthetic scenes.

grbo data prepare --input GLOB... --out DIR [--workers N] [--skip-bad]
grbo data stats PATH... [--json] [--limit N] [--skip-bad]
grbo data info FILE                 (Scenario TFRecord, prepared cache, or WOSAC submission)
grbo data synth --num N --seed S --out DIR [--per-shard K] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
from collections import Counter
from pathlib import Path

from grbo.constants import AgentKind, MapKind
from grbo.errors import DataError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "data",
        help="WOMD data: prepare, stats, info, synth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="data_command", metavar="ACTION")

    pr = sub.add_parser("prepare", help="convert Scenario TFRecords into a fast scene cache (resumable)")
    pr.add_argument(
        "--input", nargs="+", required=True, metavar="GLOB", help="TFRecord files, globs or folders"
    )
    pr.add_argument("--out", required=True, metavar="DIR")
    pr.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    pr.add_argument("--skip-bad", action="store_true", help="log and count bad records instead of failing")
    pr.add_argument("--no-progress", action="store_true")
    pr.set_defaults(func=_prepare)

    st = sub.add_parser(
        "stats", help="scene statistics (agents, speeds, interaction, turns, collisions, map)"
    )
    st.add_argument("paths", nargs="+", metavar="PATH", help="TFRecord files, globs, folders or a cache")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.add_argument("--limit", type=int, default=None, help="use the first N scenes")
    st.add_argument("--skip-bad", action="store_true")
    st.set_defaults(func=_stats)

    inf = sub.add_parser("info", help="short summary of a Scenario TFRecord, cache or submission")
    inf.add_argument("file")
    inf.add_argument("--max-scenes", type=int, default=10, help="scenes listed one per line (default 10)")
    inf.set_defaults(func=_info)

    sy = sub.add_parser("synth", help="write synthetic scenes (grbo.data.synth) as Scenario TFRecords")
    sy.add_argument("--num", type=int, required=True)
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--out", required=True, metavar="DIR")
    sy.add_argument("--per-shard", type=int, default=100, metavar="K", help="scenes per shard (default 100)")
    sy.add_argument("--workers", type=int, default=1, help="processes, one shard each at a time")
    sy.add_argument("--no-progress", action="store_true")
    sy.set_defaults(func=_synth)
    p.set_defaults(func=lambda args: p.print_help() or 1)


def _prepare(args: argparse.Namespace) -> int:
    from grbo.data.cache import prepare

    index = prepare(
        args.input, args.out, workers=args.workers, skip_bad=args.skip_bad, progress=not args.no_progress
    )
    print(
        f"cache {args.out}: {index['num_scenes']} scenes in {index['num_shards']} shards "
        f"({index['converted']} converted now, {index['reused']} already done, "
        f"{index['skipped']} bad records skipped); index {Path(args.out) / 'index.json'}"
    )
    return 0


def _iter_scenes(paths: list[str], skip_bad: bool):
    from grbo.data.cache import is_cache_dir
    from grbo.data.dataset import ScenarioStream
    from grbo.data.womd import read_scenarios

    for p in paths:
        if is_cache_dir(p):
            yield from ScenarioStream(p)
        else:
            yield from read_scenarios(p, skip_bad=skip_bad)


def _stats(args: argparse.Namespace) -> int:
    from itertools import islice

    from grbo.data.stats import format_stats, scene_stats

    stats = scene_stats(islice(_iter_scenes(args.paths, args.skip_bad), args.limit))
    if not stats.get("num_scenes"):
        raise DataError(f"{' '.join(args.paths)}: no scenes")
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def _scene_line(s) -> str:
    a, m = s.agents, s.map
    kinds = Counter(a.kind[0].tolist())
    mk = Counter(m.kind[0].tolist())
    agents = "/".join(str(kinds.get(int(k), 0)) for k in AgentKind)
    feats = " ".join(f"{k.name.lower()}={mk[int(k)]}" for k in MapKind if mk.get(int(k)))
    lit = int(s.signals.valid[0].any(0).sum())
    return (
        f"  {s.scenario_id[0]:<18} agents {a.xyz.shape[1]:>4} (veh/ped/cyc/oth {agents}) "
        f"sim {int(a.sim_mask.sum()):>3} predict {int(a.to_predict.sum())} sdc {int(s.sdc_index[0])} | "
        f"{feats} | signals {s.signals.lane.shape[1]} lanes at {lit} steps"
    )


def _info(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    from grbo.data.cache import is_cache_dir, load_index

    if is_cache_dir(path):
        idx = load_index(path)
        size = sum(s["bytes"] for s in idx["shards"])
        print(
            f"{path}: grbo scene cache v{idx['version']}, {idx['num_scenes']} scenes in {idx['num_shards']} "
            f"shards, {size / 1e6:.1f} MB, {idx['skipped']} bad records skipped when prepared"
        )
        return 0
    if path.name.endswith((".tar.gz", ".tgz")) or ".binproto" in path.name:
        return _info_submission(path)
    from grbo.data.tfrecord import index_records
    from grbo.data.womd import read_scenarios

    n = len(index_records(path))
    print(f"{path}: Scenario TFRecord, {n} records, {path.stat().st_size / 1e6:.2f} MB")
    for k, s in enumerate(read_scenarios(path)):
        if k >= args.max_scenes:
            print(f"  ... {n - k} more")
            break
        print(_scene_line(s))
    return 0


def _info_submission(path: Path) -> int:
    from grbo.data.submission import read_submission

    subs = read_submission(path)
    srs = [sr for s in subs for sr in s.scenario_rollouts]
    first = subs[0] if subs else None
    print(f"{path}: WOSAC submission, {len(subs)} shard(s), {len(srs)} scenarios")
    if first is not None:
        print(
            f"  type {first.submission_type} method {first.unique_method_name!r} "
            f"account {first.account_name!r} params {first.num_model_parameters!r}"
        )
    for sr in srs[:10]:
        js = sr.joint_scenes
        n_obj = len(js[0].simulated_trajectories) if js else 0
        steps = len(js[0].simulated_trajectories[0].center_x) if n_obj else 0
        print(f"  {sr.scenario_id:<18} {len(js)} joint scenes x {n_obj} objects x {steps} steps")
    return 0


def _synth_shard(task: tuple[int, int, int, int, str]) -> int:
    """Write shard ``k`` of ``total``: scenes start .. stop-1 of ``seed``."""
    k, start, stop, seed, path = task
    from grbo.data import synth
    from grbo.data.womd import write_scenarios

    if hasattr(synth, "generate_scene"):  # scene i is a pure function of (seed, i): shards in parallel
        scenes = (synth.generate_scene(seed, i) for i in range(start, stop))
    else:
        from itertools import islice

        scenes = islice(synth.generate(stop, seed), start, stop)
    return write_scenarios(path, scenes)


def _synth(args: argparse.Namespace) -> int:
    if args.num <= 0 or args.per_shard <= 0:
        raise DataError(f"--num ({args.num}) and --per-shard ({args.per_shard}) must be positive")
    try:
        from grbo.data import synth  # noqa: F401
    except ImportError as e:
        raise DataError(f"grbo.data.synth is not available ({e})") from None
    from tqdm import tqdm

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_shards = math.ceil(args.num / args.per_shard)
    tasks = [
        (
            k,
            k * args.per_shard,
            min(args.num, (k + 1) * args.per_shard),
            args.seed,
            str(out / f"synth.tfrecord-{k:05d}-of-{n_shards:05d}"),
        )
        for k in range(n_shards)
    ]
    bar = tqdm(total=args.num, unit="scene", desc="synth", disable=args.no_progress, file=sys.stderr)
    written = 0
    if args.workers > 1 and n_shards > 1:
        with mp.get_context("spawn").Pool(min(args.workers, n_shards, os.cpu_count() or 1)) as pool:
            for n in pool.imap(_synth_shard, tasks):
                written += n
                bar.update(n)
    else:
        for t in tasks:
            n = _synth_shard(t)
            written += n
            bar.update(n)
    bar.close()
    print(f"wrote {written} synthetic scenes (seed {args.seed}) in {n_shards} shard(s) to {out}")
    return 0
