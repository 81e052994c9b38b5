"""Candidate rollouts for the planner from the shared rollout engine (``grbo.sim.rollout``).

One engine call draws all n candidates of a replanning step with the ``warm_k`` sampler: the
first ``warm_rows`` rows give the ego the previous plan as target (Warm-K); the other rows, and
every other agent, have no target, and ``warm_k`` without a target is exactly ``top_k`` (same
draws from the generator). So a hybrid set costs one map encoding and one batched rollout.

The map encoding is also reused across the replanning steps of a scene (``cache_map``): the
encoder sees only frame-invariant inputs (segment shapes in their own frame, relative poses of
neighbouring segments, categories), so only the segments' working-frame poses change when the
working frame follows the SDC; they are swapped in. A change of signal states re-encodes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor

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
                 engine: RolloutEngine | None = None, cache_map: bool = True) -> None:
        self.policy, self.k, self.temperature = policy, k, temperature
        self.engine = engine or RolloutEngine()
        self.cache_map = cache_map
        self._cached: tuple[str, Tensor, Any] | None = None  # (scenario id, map_light, MapEncoding)

    def map_encoding(self, scn: Scenario, inputs: Any) -> Any:
        """The policy's map encoding of ``inputs`` (from the cache when the scene is the same)."""
        sid, light = scn.scenario_id[0], inputs.map_light
        hit = self._cached
        if self.cache_map and hit is not None and hit[0] == sid and hit[1].shape == light.shape \
                and bool(torch.equal(hit[1], light)) and hit[2].pose.shape[1] == inputs.map_xy.shape[1]:
            pose = torch.cat([inputs.map_xy, inputs.map_heading.unsqueeze(-1)], -1)
            return dataclasses.replace(hit[2], pose=pose)
        enc = self.policy.encode_map(inputs, decoding=True)
        self._cached = (sid, light, enc) if self.cache_map else None
        return enc

    @torch.no_grad()
    def __call__(self, scn: Scenario, n: int, *, warm: WarmStart | None, warm_rows: int,
                 gen: torch.Generator) -> Candidates:
        inputs = self.policy.prepare(scn)
        map_enc = self.map_encoding(scn, inputs) if hasattr(self.policy, "encode_map") else None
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
                                 target_valid=valid, map_enc=map_enc, k=self.k, t_warm=t_warm,
                                 temperature=self.temperature)
        return Candidates(traj=ro.traj, pose=ro.pose, valid=ro.token_valid[..., 0])
