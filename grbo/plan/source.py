"""Candidate rollouts for the planner from the shared rollout engine (``grbo.sim.rollout``).

One engine call draws all n candidates of a replanning step with the ``warm_k`` sampler: the
first ``warm_rows`` rows give the ego the previous plan as target (Warm-K); the other rows, and
every other agent, have no target, and ``warm_k`` without a target is exactly ``top_k`` (same
draws from the generator). So a hybrid set costs one map encoding and one batched rollout.
"""

from __future__ import annotations

from typing import Any

import torch

from grbo.constants import NUM_FUTURE_TOKENS
from grbo.data.scenario import Scenario
from grbo.plan.planner import Candidates, WarmStart
from grbo.sim.rollout import RolloutEngine


class EngineSource:
    """``CandidateSource`` over a policy (``SmartPolicy`` or anything the engine accepts).

    k / temperature: the top-K sampling of both candidate kinds (CAT-K's WOSAC default is 48;
    planners usually sample narrower).
    """

    def __init__(self, policy: Any, *, k: int = 8, temperature: float = 1.0,
                 engine: RolloutEngine | None = None) -> None:
        self.policy, self.k, self.temperature = policy, k, temperature
        self.engine = engine or RolloutEngine()

    @torch.no_grad()
    def __call__(self, scn: Scenario, n: int, *, warm: WarmStart | None, warm_rows: int,
                 gen: torch.Generator) -> Candidates:
        inputs = self.policy.prepare(scn)
        a = scn.agents.xyz.shape[1]
        target = valid = None
        t_warm = 0
        if warm is not None and warm_rows > 0 and warm.t_warm > 0:
            dev = inputs.pose.device
            target = torch.zeros(n, a, NUM_FUTURE_TOKENS, 3, device=dev)
            valid = torch.zeros(n, a, NUM_FUTURE_TOKENS, dtype=torch.bool, device=dev)
            target[:warm_rows, warm.agent] = warm.target.to(dev)
            valid[:warm_rows, warm.agent] = warm.target_valid.to(dev)
            t_warm = warm.t_warm
        ro = self.engine.rollout(self.policy, None, "warm_k", n, gen=gen, inputs=inputs, target=target,
                                 target_valid=valid, k=self.k, t_warm=t_warm, temperature=self.temperature)
        return Candidates(traj=ro.traj, pose=ro.pose, valid=ro.token_valid[..., 0])
