"""Rewards of post-training rollouts (grbo.train.rewards) on hand-made trajectories."""

from __future__ import annotations

import pytest
import torch

from grbo.constants import NUM_STEPS, AgentKind, MapKind
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals
from grbo.train.posttrain_config import RewardConfig
from grbo.train.rewards import compute_rewards, kinematic_penalty

T = 80


def _scene(size: list[list[float]], kind: list[int], edge: list[list[float]] | None = None) -> Scenario:
    """One scene with A agents valid at every step (their logged tracks do not matter here)."""
    a = len(size)
    agents = AgentTracks(
        xyz=torch.zeros(1, a, NUM_STEPS, 3), heading=torch.zeros(1, a, NUM_STEPS),
        velocity=torch.zeros(1, a, NUM_STEPS, 2), valid=torch.ones(1, a, NUM_STEPS, dtype=torch.bool),
        size=torch.tensor(size)[None], kind=torch.tensor(kind)[None], object_id=torch.arange(a)[None],
        is_sdc=(torch.arange(a) == 0)[None], to_predict=torch.zeros(1, a, dtype=torch.bool),
        of_interest=torch.zeros(1, a, dtype=torch.bool), mask=torch.ones(1, a, dtype=torch.bool))
    pts = torch.tensor(edge or [[0.0, 0.0], [1.0, 0.0]])
    n = len(pts)
    pts3 = torch.cat([pts, torch.zeros(n, 1)], -1)
    mp = MapPolylines(
        points=pts3[None], point_dir=torch.zeros(1, n, 2), point_polyline=torch.zeros(1, n, dtype=torch.long),
        point_valid=torch.ones(1, n, dtype=torch.bool),
        kind=torch.tensor([[int(MapKind.ROAD_EDGE) if edge else int(MapKind.LANE)]]),
        type=torch.ones(1, 1, dtype=torch.long), feature_id=torch.zeros(1, 1, dtype=torch.long),
        start=torch.zeros(1, 1, dtype=torch.long), length=torch.tensor([[n]]), speed_limit=torch.zeros(1, 1),
        valid=torch.ones(1, 1, dtype=torch.bool), links=torch.zeros(1, 0, 3, dtype=torch.long),
        link_valid=torch.zeros(1, 0, dtype=torch.bool))
    sig = TrafficSignals(
        lane=torch.zeros(1, 0, dtype=torch.long), lane_id=torch.zeros(1, 0, dtype=torch.long),
        state=torch.zeros(1, 0, NUM_STEPS, dtype=torch.long), valid=torch.zeros(1, 0, NUM_STEPS, dtype=torch.bool),
        stop_point=torch.zeros(1, 0, 3), mask=torch.zeros(1, 0, dtype=torch.bool))
    return Scenario(("rewards",), agents, mp, sig).validate()


def _straight(x0: float, y0: float, vx: float, vy: float = 0.0) -> torch.Tensor:
    t = torch.arange(1, T + 1, dtype=torch.float32) * 0.1
    heading = torch.full((T,), float(torch.atan2(torch.tensor(vy), torch.tensor(vx))) if (vx or vy) else 0.0)
    return torch.stack([x0 + vx * t, y0 + vy * t, heading], -1)


def test_collision_reward_is_per_agent_and_uses_real_sizes():
    scn = _scene([[4.0, 2.0, 1.5], [4.0, 2.0, 1.5], [4.0, 2.0, 1.5]], [0, 0, 0]).repeat_interleave(2)
    # rollout 0: agents 0 and 1 drive head-on along y=0 and meet at x=0 after 2 s; agent 2 far away
    r0 = torch.stack([_straight(-20, 0, 10), _straight(20, 0, -10), _straight(0, 50, 5)])
    # rollout 1: agent 1 uses the other lane (y = 3 m: 1 m gap between 2 m wide boxes)
    r1 = torch.stack([_straight(-20, 0, 10), _straight(20, 3, -10), _straight(0, 50, 5)])
    traj = torch.stack([r0, r1])
    valid = torch.ones(2, 3, T, dtype=torch.bool)
    terms = compute_rewards(traj, valid, scn, RewardConfig(), group_size=2)
    assert terms.collided.tolist() == [[True, True, False], [False, False, False]]
    assert terms.reward.tolist() == [[-1.0, -1.0, 0.0], [0.0, 0.0, 0.0]]

    # two pedestrians 0.8 m apart: canonical 1 x 1 m boxes would overlap, their real 0.5 x 0.5 m do not
    ped = _scene([[0.5, 0.5, 1.8], [0.5, 0.5, 1.8]], [int(AgentKind.PEDESTRIAN)] * 2)
    traj = torch.stack([_straight(0, 0, 1), _straight(0, 0.8, 1)])[None]
    terms = compute_rewards(traj, torch.ones(1, 2, T, dtype=torch.bool), ped, RewardConfig())
    assert not bool(terms.collided.any())


def test_invalid_agents_get_no_reward():
    scn = _scene([[4.0, 2.0, 1.5], [4.0, 2.0, 1.5]], [0, 0])
    traj = torch.stack([_straight(0, 0, 5), _straight(0, 0, 5)])[None]  # identical boxes: overlap
    valid = torch.ones(1, 2, T, dtype=torch.bool)
    valid[0, 1] = False
    terms = compute_rewards(traj, valid, scn, RewardConfig())
    assert terms.reward.tolist() == [[0.0, 0.0]] and terms.mask.tolist() == [[True, False]]


def test_kinematic_penalty_is_zero_for_smooth_motion_and_counts_jumps():
    cfg = RewardConfig()
    smooth = _straight(0, 0, 10)[None, None]
    valid = torch.ones(1, 1, T, dtype=torch.bool)
    kind = torch.zeros(1, 1, dtype=torch.long)
    assert float(kinematic_penalty(smooth, valid, kind, cfg)) == 0.0
    jumpy = smooth.clone()
    jumpy[..., 40:, 0] += 1.0  # a 1 m jump in one step: +10 m/s then -10 m/s -> 100 m/s^2 twice
    pen = float(kinematic_penalty(jumpy, valid, kind, cfg))
    assert pen == pytest.approx(2 / (T - 2), rel=1e-5)  # two steps at the cap of 1, of 78 steps
    terms = compute_rewards(jumpy, valid, _scene([[4.0, 2.0, 1.5]], [0]), RewardConfig(realism=0.5))
    assert float(terms.reward) == pytest.approx(-0.5 * pen, rel=1e-5)


def test_offroad_term_flags_vehicles_crossing_the_road_edge():
    # edge along +x: the road lies on its left (y > 0)
    scn = _scene([[4.0, 2.0, 1.5], [4.0, 2.0, 1.5]], [0, 0], edge=[[-200.0, 0.0], [200.0, 0.0]])
    stay = _straight(0, 10, 5)
    leave = _straight(80, 10, 0.0, -3.0)  # drives 24 m towards -y, crossing y = 0
    traj = torch.stack([stay, leave])[None]
    valid = torch.ones(1, 2, T, dtype=torch.bool)
    terms = compute_rewards(traj, valid, scn, RewardConfig(collision=1.0, offroad=1.0))
    assert terms.offroad.tolist() == [[False, True]]
    assert terms.reward.tolist() == [[0.0, -1.0]]
