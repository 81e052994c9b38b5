"""Test doubles for the planner tests (built in code, no files).

``ConstantVelocityPolicy`` implements the rollout engine's policy protocol (``prepare``,
``begin``, ``step``, ``vocab``) with a transparent distribution: the logit of a token is minus
the squared distance (in units of ``sigma`` metres) between its end pose and where constant
velocity would take the agent in 0.5 s. Sampling from its top-K is a random walk of speed and
yaw, which is exactly the kind of plan-to-plan jitter Warm-K is meant to remove.
"""

from __future__ import annotations

from torch import Tensor

from grbo.geometry import rotate, wrap_angle
from grbo.model.inputs import build_inputs


class ConstantVelocityPolicy:
    def __init__(self, vocab, sigma: float = 0.6, sigma_heading: float = 0.1):
        self.vocab, self.sigma, self.sigma_heading = vocab, sigma, sigma_heading

    def prepare(self, scn):
        return build_inputs(scn, self.vocab)

    def begin(self, inp, group_size: int = 1, map_enc=None):
        def rep(t):
            return t.repeat_interleave(group_size, 0)

        cache = {"ttype": rep(inp.ttype), "prev": rep(inp.pose[:, :, 0]), "cur": rep(inp.pose[:, :, 1])}
        return self._logits(cache), cache

    def step(self, cache, token: Tensor, pose: Tensor, valid: Tensor) -> Tensor:
        cache["prev"], cache["cur"] = cache["cur"], pose
        return self._logits(cache)

    def _logits(self, cache) -> Tensor:
        prev, cur = cache["prev"], cache["cur"]
        d = rotate(cur[..., :2] - prev[..., :2], -cur[..., 2])  # [N, A, 2] last motion, current frame
        dh = wrap_angle(cur[..., 2] - prev[..., 2])
        end = self.vocab.end_pose[cache["ttype"]]  # [N, A, K, 3]
        pos = ((end[..., :2] - d[..., None, :]) ** 2).sum(-1) / self.sigma**2
        head = wrap_angle(end[..., 2] - dh[..., None]) ** 2 / self.sigma_heading**2
        return -0.5 * (pos + head)
