"""Training data: loss-agent mask, AV-distance filter, batch order (seeded, resumable, sharded)."""

from __future__ import annotations

import torch

from grbo.constants import NUM_STEPS, NUM_TOKEN_SLOTS
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals
from grbo.tokens.match import AgentTokens
from grbo.train.config import DataConfig, SynthSpec
from grbo.train.data import (
    EpochBatchSampler,
    collate_samples,
    filter_far_from_av,
    loss_agent_mask,
    prepare_sample,
)

CFG = DataConfig(synthetic=SynthSpec())


def _scene(x0: list[float], *, valid_from: list[int] | None = None, role: list[bool] | None = None,
           speed: float = 0.0, sid: str = "s") -> Scenario:
    """B = 1 scene of agents on the x axis at x0[i] (metres), moving along +x at ``speed``; agent 0
    is the SDC. valid_from[i]: first valid step. role[i]: tracks_to_predict."""
    a = len(x0)
    t = torch.arange(NUM_STEPS, dtype=torch.float32) * 0.1
    xyz = torch.zeros(1, a, NUM_STEPS, 3)
    xyz[0, :, :, 0] = torch.tensor(x0)[:, None] + speed * t
    valid = torch.ones(1, a, NUM_STEPS, dtype=torch.bool)
    for i, s in enumerate(valid_from or []):
        valid[0, i, :s] = False
    z = lambda *s, d=torch.float32: torch.zeros(1, *s, dtype=d)  # noqa: E731
    sdc = torch.zeros(1, a, dtype=torch.bool)
    sdc[0, 0] = True
    agents = AgentTracks(
        xyz=xyz, heading=z(a, NUM_STEPS), velocity=z(a, NUM_STEPS, 2), valid=valid,
        size=torch.tensor([4.8, 2.0, 1.6]).repeat(1, a, 1), kind=z(a, d=torch.long),
        object_id=torch.arange(a)[None], is_sdc=sdc,
        to_predict=torch.tensor([role or [False] * a]), of_interest=z(a, d=torch.bool),
        mask=torch.ones(1, a, dtype=torch.bool))
    mp = MapPolylines(points=z(0, 3), point_dir=z(0, 2), point_polyline=z(0, d=torch.long),
                      point_valid=z(0, d=torch.bool), kind=z(0, d=torch.long), type=z(0, d=torch.long),
                      feature_id=z(0, d=torch.long), start=z(0, d=torch.long), length=z(0, d=torch.long),
                      speed_limit=z(0), valid=z(0, d=torch.bool), links=z(0, 3, d=torch.long),
                      link_valid=z(0, d=torch.bool))
    sig = TrafficSignals(lane=z(0, d=torch.long), lane_id=z(0, d=torch.long),
                         state=z(0, NUM_STEPS, d=torch.long),
                         valid=z(0, NUM_STEPS, d=torch.bool), stop_point=z(0, 3), mask=z(0, d=torch.bool))
    return Scenario((sid,), agents, mp, sig).validate()


def test_train_mask_rules():
    # 0 SDC; 1 at 50 m; 2 at 120 m (too far); 3 role agent at 300 m (kept anyway);
    # 4 at 10 m but valid only from step 87 (dropped: not valid at step 10);
    # 5 at 20 m, valid from step 10 but only 3 future steps -> see below
    scn = _scene([0.0, 50.0, 120.0, 300.0, 10.0, 20.0], valid_from=[0, 0, 0, 0, 87, 0],
                 role=[False, False, False, True, False, False])
    scn.agents.valid[0, 5, 14:] = False  # agent 5: future steps 11, 12, 13 only
    sample = prepare_sample(scn, CFG, torch.Generator().manual_seed(0))
    assert sample.scene.agents.object_id[0].tolist() == [0, 1, 2, 3, 5]  # agent 4 removed
    assert sample.train_mask[0].tolist() == [True, True, False, True, False]


def test_train_max_num_subsamples_only_non_role_agents():
    x0 = [float(i) * 3.0 for i in range(40)]
    role = [i in (0, 7, 9) for i in range(40)]
    scn = _scene(x0, role=role)
    cfg = DataConfig(synthetic=SynthSpec(), train_max_num=10)
    masks = [loss_agent_mask(scn, cfg, torch.Generator().manual_seed(s)) for s in range(3)]
    for m in masks:
        assert int(m.sum()) == 10 and bool(m[[0, 7, 9]].all())
    assert not torch.equal(masks[0], masks[1])  # the subset depends on the generator
    assert torch.equal(masks[0], loss_agent_mask(scn, cfg, torch.Generator().manual_seed(0)))


def test_collate_pads_train_mask_with_false():
    a = prepare_sample(_scene([0.0, 5.0, 9.0], sid="a"), CFG, torch.Generator())
    b = prepare_sample(_scene([0.0], sid="b"), CFG, torch.Generator())
    batch = collate_samples([a, b])
    assert batch.scene.scenario_id == ("a", "b")
    assert batch.train_mask.tolist() == [[True, True, True], [True, False, False]]


def _tokens(b: int, a: int) -> AgentTokens:
    ones = torch.ones(b, a, NUM_TOKEN_SLOTS, dtype=torch.bool)
    zeros3 = torch.zeros(b, a, NUM_TOKEN_SLOTS, 3)
    return AgentTokens(token=torch.zeros(b, a, NUM_TOKEN_SLOTS, dtype=torch.long), valid=ones, pose=zeros3,
                       gt_pose=zeros3, gt_valid=ones.clone(), ttype=torch.zeros(b, a, dtype=torch.long),
                       start_pose=torch.zeros(b, a, 3))


def test_far_from_av_filter_uses_distance_at_each_step():
    # agent 1 starts 100 m ahead of the standing SDC and drives away at 10 m/s: it is 150 m away at
    # t = 5 s (step 50), so slots ending after step 50 (and the one spanning 45..50) are invalid.
    scn = _scene([0.0, 100.0, 149.0], speed=0.0)
    scn.agents.xyz[0, 1, :, 0] = 100.0 + 10.0 * torch.arange(NUM_STEPS) * 0.1
    out = filter_far_from_av(_tokens(1, 3), scn, 150.0)
    # agent 1 is 100 + step metres from the SDC; slot s spans the boundaries 5s and 5s + 5
    near = [100.0 + 1.0 * step < 150.0 for step in range(0, 91, 5)]
    want = [near[s] and near[s + 1] for s in range(NUM_TOKEN_SLOTS)]
    assert out.valid[0, 1].tolist() == want and want.count(True) == 9
    assert bool(out.valid[0, 0].all()) and bool(out.valid[0, 2].all())  # 149 m stays in
    assert out.gt_valid[0, 1].tolist() == near[1:]


def test_sampler_order_is_seeded_and_resumable():
    s = EpochBatchSampler(10, 3, seed=7)
    assert len(s) == 4
    epochs = [list(s) for _ in range(3)]  # each iter() is the next epoch
    flat0 = [i for b in epochs[0] for i, e in b]
    assert sorted(flat0) == list(range(10)) and all(e == 0 for b in epochs[0] for _, e in b)
    assert [i for b in epochs[1] for i, _ in b] != flat0  # reshuffled per epoch
    again = EpochBatchSampler(10, 3, seed=7)
    assert [list(again) for _ in range(3)] == epochs
    # resume after 6 global batches = epoch 1, batch 2
    r = EpochBatchSampler(10, 3, seed=7)
    r.start_at(6)
    assert list(r) == epochs[1][2:] and list(r) == epochs[2]
    other = EpochBatchSampler(10, 3, seed=8)
    assert list(other) != epochs[0]


def test_sampler_shards_ranks_without_overlap():
    parts = [EpochBatchSampler(10, 2, seed=1, rank=r, world_size=4) for r in range(4)]
    lens = {len(p) for p in parts}
    assert lens == {2}  # ceil(10 / 4) = 3 scenes per rank -> 2 batches each
    seen = [i for p in parts for b in p for i, _ in b]
    assert len(seen) == 12 and set(seen) == set(range(10))  # 2 padded by wrap-around


def test_cost_balanced_ranks_cover_the_same_scenes_with_even_loads():
    costs = [1.0, 9.0, 2.0, 8.0, 3.0, 7.0, 4.0, 6.0, 5.0, 5.0, 10.0, 1.0]
    plain = [EpochBatchSampler(12, 3, seed=2, rank=r, world_size=2) for r in range(2)]
    even = [EpochBatchSampler(12, 3, seed=2, rank=r, world_size=2, costs=costs) for r in range(2)]
    for epoch in range(3):
        a = [list(p) for p in plain]  # [rank][batch] -> [(scene, epoch)]
        b = [list(p) for p in even]
        assert [len(x) for x in b] == [2, 2] and all(len(batch) == 3 for x in b for batch in x)
        for step in range(2):  # the same scenes in every global step, dealt differently
            scenes = [sorted(i for r in range(2) for i, _ in x[r][step]) for x in (a, b)]
            assert scenes[0] == scenes[1]
            loads = [sum(costs[i] for i, _ in b[r][step]) for r in range(2)]
            plain_loads = [sum(costs[i] for i, _ in a[r][step]) for r in range(2)]
            assert max(loads) <= max(plain_loads)
        assert all(e == epoch for x in b for batch in x for _, e in batch)
    one = EpochBatchSampler(12, 3, seed=2, costs=costs)  # one process: the plain order
    assert list(one) == list(EpochBatchSampler(12, 3, seed=2))
    # greedy deal of one global batch, largest first to the lighter rank: costs 10, 6, 5, 4, 2, 1 ->
    # {10, 4, 1} = 15 and {6, 5, 2} = 13 (the round-robin split {10, 5, 2} / {6, 4, 1}: 17 / 11)
    deal = EpochBatchSampler(6, 3, seed=0, shuffle=False, rank=0, world_size=2, costs=[10, 6, 5, 4, 2, 1])
    other = EpochBatchSampler(6, 3, seed=0, shuffle=False, rank=1, world_size=2, costs=[10, 6, 5, 4, 2, 1])
    assert sorted(i for i, _ in list(deal)[0]) == [0, 3, 5] and sorted(i for i, _ in list(other)[0]) == [1, 2, 4]


def test_scene_costs_grow_with_agents_and_map():
    from grbo.data.synth import generate
    from grbo.train.data import scene_costs

    scenes = list(generate(3, 0))
    costs = scene_costs(scenes)
    agent_steps = [float(s.agents.valid.sum()) for s in scenes]
    assert all(c > a > 0 for c, a in zip(costs, agent_steps))
    assert scene_costs(tuple(scenes)) is None  # unknown sequence types: no balancing
