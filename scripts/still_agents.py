"""How far a policy moves the agents that stand still in the log, under top-K sampling.

    python scripts/still_agents.py --checkpoint runs/goal/policy.pt [--k 1 8 48] [--scenes 3]
        [--seed 100] [--rollouts 4]

Open-loop rollouts (8 s) on generated scenes (generator seed ``--seed``). An agent stands still
when its logged position moves less than 1 m between indices 10 and 90. Prints, per K, the mean
8-s displacement of those agents and of all simulated ones, against the log. A model whose
"stay" token is not dominant drives parked cars away under sampling, which shows here first.
"""

from __future__ import annotations

import argparse

import torch

from grbo.data.synth import generate
from grbo.model.checkpoint import load_policy
from grbo.sim.rollout import RolloutEngine


def displacement(policy, scn, k: int, rollouts: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (simulated [G, n] and logged [n] 8-s displacements, metres) of the sim agents valid at 10 and 90."""
    with torch.no_grad():
        ro = RolloutEngine().rollout(policy, scn, "top_k", rollouts, gen=torch.Generator().manual_seed(0), k=k)
    a = scn.agents
    ok = a.sim_mask[0] & a.valid[0, :, 10] & a.valid[0, :, 90]
    sim = (ro.traj[:, :, -1, :2] - ro.traj[:, :, 0, :2]).norm(dim=-1)[:, ok]
    return sim, (a.xy[0, ok, 90] - a.xy[0, ok, 10]).norm(dim=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--k", type=int, nargs="+", default=[1, 8, 48])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--rollouts", type=int, default=4)
    args = ap.parse_args()
    policy = load_policy(args.checkpoint)[0].eval()
    scenes = list(generate(args.scenes, args.seed))
    for k in args.k:
        sims, logs = zip(*(displacement(policy, s, k, args.rollouts) for s in scenes))
        sim, log = torch.cat(sims, 1), torch.cat(logs)
        still = log < 1.0
        print(f"top-{k}: still agents {int(still.sum())}/{len(log)} move {float(sim[:, still].mean()):.1f} m "
              f"(log {float(log[still].mean()):.1f} m); all agents {float(sim.mean()):.1f} m "
              f"(log {float(log.mean()):.1f} m)")


if __name__ == "__main__":
    main()
