"""Open-loop WOSAC-protocol evaluation: 32 rollouts of 8 s per scene from the shared rollout
engine, scored by the WOSAC realism metrics (``grbo.metrics.realism``).

Multi-process / multi-GPU: with ``WORLD_SIZE`` > 1 in the environment (torchrun, SLURM), rank r
evaluates scenes r, r + W, ...; ``gather_rank_results`` merges the ranks' files.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from grbo.constants import AUTO_TABLE, WOSAC_ROLLOUTS
from grbo.data.scenario import Scenario
from grbo.fsutil import atomic_write_text

# paper column -> official bucketed field
_BUCKETED = {
    "realism_meta_metric": "realism_meta_metric", "kinematic": "kinematic_metrics",
    "interactive": "interactive_metrics", "map_based": "map_based_metrics", "min_ade": "min_ade",
    "collision_rate": "simulated_collision_rate", "offroad_rate": "simulated_offroad_rate",
    "traffic_light_violation_rate": "simulated_traffic_light_violation_rate",
}


def scene_seed(seed: int, scenario_id: str) -> int:
    """A per-scene seed, so a scene's rollouts do not depend on which other scenes are evaluated."""
    h = hashlib.sha256(f"{seed}:{scenario_id}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def wosac_arrays(ro: Any, b: int, scn: Scenario) -> dict[str, np.ndarray]:
    """Rollouts of scene b in the WOSAC / test-vector npz layout (numpy, float32).

    ro: a ``grbo.sim.rollout.Rollout`` of B scenes x G rollouts; scn: the B scenes (not repeated).
    Returns x, y, z, heading [G, N, 80] for the N sim agents (valid at step 10, scenario track
    order), object_ids int64 [N], scenario_id; z is the logged z at step 10, held constant.
    """
    from grbo.metrics.realism import rollouts_from_traj

    g = ro.group_size
    arrays = rollouts_from_traj(scn, ro.traj[b * g:(b + 1) * g].detach(), b)
    out = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in arrays.items() if k != "object_ids"}
    out["object_ids"] = arrays["object_ids"].cpu().numpy().astype(np.int64)
    out["scenario_id"] = np.array(scn.scenario_id[b])
    return out


def scene_row(scenario_id: str, metrics: dict[str, Any], num_agents: int) -> dict[str, Any]:
    """One per-scene row: the paper's columns plus every official ``SimAgentMetrics`` field."""
    bucketed, sim = metrics["bucketed_metrics"], metrics["sim_agent_metrics"]
    row: dict[str, Any] = {"scenario_id": scenario_id, "sim_agents": num_agents}
    row.update({k: float(bucketed[v]) for k, v in _BUCKETED.items()})
    row.update({f"wosac/{k}": float(v) for k, v in sim.items() if k != "scenario_id"})
    return row


def rollout_scenes(policy: Any, scenes: Iterable[Scenario], *, rollouts: int = WOSAC_ROLLOUTS,
                   sampler: str = "top_k", sampler_kw: dict[str, Any] | None = None, seed: int = 0,
                   device: str | torch.device = "cpu",
                   precision: str = "fp32", edge_table_size: int = AUTO_TABLE
                   ) -> Iterator[tuple[Scenario, dict[str, np.ndarray]]]:
    """Yield (scene, WOSAC arrays) for every scene: ``rollouts`` joint rollouts in eval mode
    (``precision``: the engine's "fp32" or "bf16"; ``edge_table_size``: its edge lookup tables,
    ``RolloutEngine``)."""
    from grbo.sim.rollout import RolloutEngine

    engine = RolloutEngine(precision=precision, edge_table_size=edge_table_size, scores=False)  # trajectories only
    kw = {"k": 48, "temperature": 1.0} if sampler_kw is None else dict(sampler_kw)
    policy.eval()
    for scn in scenes:
        scn = scn.to(device)
        gen = torch.Generator(device=torch.device(device)).manual_seed(scene_seed(seed, scn.scenario_id[0]))
        with torch.no_grad():
            ro = engine.rollout(policy, scn, sampler, rollouts, gen=gen, **kw)
        yield scn, wosac_arrays(ro, 0, scn)


def evaluate_policy(policy: Any, scenes: Iterable[Scenario], *, rollouts: int = WOSAC_ROLLOUTS,
                    sampler: str = "top_k", sampler_kw: dict[str, Any] | None = None, seed: int = 0,
                    config: str = "2025", device: str | torch.device = "cpu", progress: bool = True,
                    total: int | None = None, precision: str = "fp32", edge_table_size: int = AUTO_TABLE
                    ) -> list[dict[str, Any]]:
    """Per-scene WOSAC metrics of a policy (one row per scene, see ``scene_row``)."""
    from tqdm import tqdm

    from grbo.metrics.realism import wosac_metrics

    rows: list[dict[str, Any]] = []
    bar = tqdm(total=total, desc="eval", unit="scene", disable=not progress, dynamic_ncols=True)
    for scn, arrays in rollout_scenes(policy, scenes, rollouts=rollouts, sampler=sampler,
                                      sampler_kw=sampler_kw, seed=seed, device=device, precision=precision,
                                      edge_table_size=edge_table_size):
        m = wosac_metrics(scn, arrays, config=config, device=device)
        rows.append(scene_row(scn.scenario_id[0], m, int(arrays["object_ids"].shape[0])))
        bar.update(1)
        bar.set_postfix(coll=f"{np.mean([r['collision_rate'] for r in rows]):.3f}",
                        rmm=f"{np.mean([r['realism_meta_metric'] for r in rows]):.4f}")
    bar.close()
    return rows


def dist_rank() -> tuple[int, int]:
    """(rank, world size) from the environment (torchrun / SLURM conventions); (0, 1) alone."""
    world = int(os.environ.get("WORLD_SIZE", os.environ.get("SLURM_NTASKS", "1")))
    rank = int(os.environ.get("RANK", os.environ.get("SLURM_PROCID", "0")))
    return rank, world


def write_rank_rows(out_dir: str | Path, rank: int, rows: list[dict[str, Any]]) -> Path:
    return atomic_write_text(Path(out_dir) / f"per_scene.rank{rank}.jsonl",
                             "".join(json.dumps(r) + "\n" for r in rows))


def gather_rank_results(out_dir: str | Path, world: int) -> list[dict[str, Any]]:
    """Merge the per-rank row files of a multi-process evaluation (in scene-id order)."""
    rows: list[dict[str, Any]] = []
    for r in range(world):
        p = Path(out_dir) / f"per_scene.rank{r}.jsonl"
        rows += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return sorted(rows, key=lambda r: r["scenario_id"])


# ---- worker processes over scenes (CPU) ---------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(checkpoint: str, device: str, threads: int) -> None:
    from grbo.model.checkpoint import load_policy

    torch.set_num_threads(threads)
    _WORKER["policy"] = load_policy(checkpoint, device=device)[0]
    _WORKER["device"] = device


def _worker_eval(job: tuple[dict[str, np.ndarray], dict[str, Any]]) -> dict[str, Any]:
    arrays, kw = job
    return evaluate_policy(_WORKER["policy"], [Scenario.from_numpy(arrays)], device=_WORKER["device"],
                           progress=False, **kw)[0]


def evaluate_checkpoint(checkpoint: str | Path, scenes: list[Scenario], *, workers: int = 1,
                        device: str = "cpu", progress: bool = True, **kw: Any) -> list[dict[str, Any]]:
    """``evaluate_policy`` of a checkpoint, with ``workers`` > 1 processes over scenes (one thread
    each: on a few CPU cores this beats one process with several threads). Rows in scene order,
    identical to a single-process run (per-scene seeds)."""
    if workers <= 1 or len(scenes) <= 1:
        from grbo.model.checkpoint import load_policy

        policy = load_policy(checkpoint, device=device)[0]
        return evaluate_policy(policy, scenes, device=device, progress=progress, total=len(scenes), **kw)
    import multiprocessing as mp

    from tqdm import tqdm

    ctx = mp.get_context("spawn")
    jobs = [(s.to("cpu").to_numpy(), kw) for s in scenes]
    rows: list[dict[str, Any]] = []
    with ctx.Pool(workers, initializer=_worker_init, initargs=(str(checkpoint), device, 1)) as pool:
        bar = tqdm(total=len(jobs), desc="eval", unit="scene", disable=not progress, dynamic_ncols=True)
        for row in pool.imap(_worker_eval, jobs):
            rows.append(row)
            bar.update(1)
            bar.set_postfix(coll=f"{np.mean([r['collision_rate'] for r in rows]):.3f}",
                            rmm=f"{np.mean([r['realism_meta_metric'] for r in rows]):.4f}")
        bar.close()
        pool.close()  # let the workers exit on their own: terminate() leaves their semaphores behind
        pool.join()
    return rows
