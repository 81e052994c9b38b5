"""``grbo metrics wosac``: official-style WOSAC realism metrics of saved rollouts for one scene.

    grbo metrics wosac --scenario FILE.tfrecord --rollouts FILE.npz --config 2025 --json

The rollouts npz has ``x, y, z, heading`` [R, N, 80] float32 and ``object_ids`` [N] (the
scenario's tracks valid at step 10), optionally ``scenario_id``, as the WOSAC test vectors.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from grbo.errors import DataError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("metrics", help="realism metrics of rollouts (WOSAC)")
    sub = p.add_subparsers(dest="metrics_command", metavar="METRIC")
    w = sub.add_parser("wosac", help="WOSAC scene metrics (official field names)")
    w.add_argument(
        "--scenario", required=True, help="Scenario TFRecord (or a file/glob read_scenarios accepts)"
    )
    w.add_argument(
        "--rollouts", required=True, help="npz with x, y, z, heading [R, N, 80] and object_ids [N]"
    )
    w.add_argument(
        "--config",
        default="2025",
        choices=["2025", "2024", "waymo_unit_test"],
        help="metrics config (default 2025)",
    )
    w.add_argument(
        "--scenario-id",
        default=None,
        help="scene to score when the file holds several (default: the npz's scenario_id, else the first)",
    )
    w.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default cpu)")
    w.add_argument("--json", action="store_true", help="print the metrics as JSON")
    w.set_defaults(func=run_wosac)
    p.set_defaults(func=lambda args: p.print_help() or 1)


def _load_rollouts(path: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 (zip/npy errors have many types)
        raise DataError(f"{path}: not a readable npz file ({exc})") from exc


def _find_scene(path: str, scenario_id: str | None):  # noqa: ANN202
    from grbo.data.womd import read_scenarios

    first = None
    for scn in read_scenarios(path):
        if scenario_id is None or scn.scenario_id[0] == scenario_id:
            return scn
        first = first or scn.scenario_id[0]
    raise DataError(
        f"{path}: no scenario with id {scenario_id!r}" + (f" (first is {first!r})" if first else "")
    )


def run_wosac(args: argparse.Namespace) -> int:
    from grbo.metrics.realism import wosac_metrics

    ro = _load_rollouts(args.rollouts)
    want = args.scenario_id or (str(ro["scenario_id"]) if "scenario_id" in ro else None)
    scn = _find_scene(args.scenario, want)
    t0 = time.perf_counter()
    out = wosac_metrics(scn, ro, args.config, device=args.device)
    elapsed = time.perf_counter() - t0
    if args.json:
        print(
            json.dumps(
                {
                    "scenario_id": scn.scenario_id[0],
                    "config": args.config,
                    **out,
                    "wall_time_s": round(elapsed, 4),
                },
                indent=2,
            )
        )
        return 0
    print(f"scenario {scn.scenario_id[0]}  config {args.config}  ({elapsed:.2f} s)")
    for group in ("bucketed_metrics", "sim_agent_metrics"):
        print(f"[{group}]")
        for k, v in out[group].items():
            if k != "scenario_id":
                print(f"  {k:40s} {v:.6f}")
    return 0
