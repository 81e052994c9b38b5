"""grbo.metrics.estimators and the realism configs on hand-computed histograms."""

from __future__ import annotations

import math

import pytest
import torch

from grbo.errors import ConfigError
from grbo.metrics import estimators
from grbo.metrics.realism import CONFIGS, FeatureConfig, bucketed_metrics, get_config


def test_bins_clip_last_edge_and_nan():
    v = torch.tensor([-1.0, 0.0, 0.99, 1.0, 2.5, 9.99, 10.0, 50.0, float("nan")])
    b = estimators.histogram_bins(v, 0.0, 10.0, 10)
    # clipped below -> bin 0; the max edge and above -> last bin; NaN -> last bin
    assert b.tolist() == [0, 0, 0, 1, 2, 9, 9, 9, 9]


def test_histogram_log_prob_with_pseudocount():
    sim = torch.tensor([[0.5, 0.5, 1.5, 3.5]])  # bins of width 1 on [0, 4]: counts 2, 1, 0, 1
    log = torch.tensor([[0.1, 2.2]])
    ll = estimators.histogram_log_prob(log, sim, 0.0, 4.0, 4, 0.1)
    total = 4 + 4 * 0.1
    assert ll[0].tolist() == pytest.approx([math.log(2.1 / total), math.log(0.1 / total)], rel=1e-6)


def test_bernoulli_estimate_is_a_two_bin_histogram():
    sim = torch.tensor([[True] * 31 + [False]])
    ll = estimators.bernoulli_log_prob(torch.tensor([[False]]), sim, 0.001)
    assert ll.item() == pytest.approx(math.log(1.001 / 32.002), rel=1e-6)


def test_independent_vs_per_step_timeseries():
    sim = torch.tensor([[[0.5, 2.5]], [[0.5, 2.5]]])  # [R=2, E=1, T=2]
    log = torch.tensor([[0.5, 0.5]])
    pooled = FeatureConfig("histogram", 1.0, 0.0, 4.0, 4, 0.0, True)
    per_step = FeatureConfig("histogram", 1.0, 0.0, 4.0, 4, 0.0, False)
    assert estimators.log_likelihood_timeseries(pooled, log, sim).exp()[0].tolist() == pytest.approx(
        [0.5, 0.5]
    )
    ps = estimators.log_likelihood_timeseries(per_step, log, sim).exp()
    assert ps[0, 0].item() == pytest.approx(1.0) and ps[0, 1].item() == 0.0


def test_config_weights_and_buckets():
    w25 = sum(c.weight for c in CONFIGS["2025"].values())
    assert w25 == pytest.approx(1.0, abs=1e-6)
    assert CONFIGS["2024"]["traffic_light_violation"].weight == 0.0
    assert CONFIGS["2024"]["distance_to_road_edge"].weight == pytest.approx(0.1)
    assert CONFIGS["2025"]["angular_speed"].min_val == pytest.approx(-0.628, abs=1e-7)
    assert get_config("challenge_2025_sim_agents") is CONFIGS["2025"]
    with pytest.raises(ConfigError, match="unknown WOSAC config"):
        get_config("2023")
    m = {f"{n}_likelihood": 0.5 for n in CONFIGS["2025"]}
    m.update(
        metametric=0.5,
        min_average_displacement_error=1.0,
        simulated_collision_rate=0.0,
        simulated_offroad_rate=0.0,
        simulated_traffic_light_violation_rate=0.0,
    )
    b = bucketed_metrics("2025", m)
    assert b["kinematic_metrics"] == pytest.approx(0.5) and b["map_based_metrics"] == pytest.approx(0.5)


def test_rollouts_from_engine_trajectories_score_like_the_npz():
    import numpy as np
    from wosac_vectors import load_case, scenario_from_export

    from grbo.metrics.realism import rollouts_from_traj, wosac_metrics

    scn = scenario_from_export()
    ro, meta, _ = load_case("constant_velocity")
    a = scn.agents
    order = {int(i): k for k, i in enumerate(ro["object_ids"])}
    traj = torch.zeros(32, a.object_id.shape[1], 80, 3)
    for j, oid in enumerate(a.object_id[0].tolist()):
        if oid in order:
            k = order[oid]
            traj[:, j] = torch.from_numpy(np.stack([ro["x"][:, k], ro["y"][:, k], ro["heading"][:, k]], -1))
    got = rollouts_from_traj(scn, traj)
    assert got["x"].shape == (32, 50, 80)
    m = wosac_metrics(scn, got, "2025")["sim_agent_metrics"]
    ref = meta["metrics"]["challenge_2025_sim_agents"]["sim_agent_metrics"]
    assert m["metametric"] == pytest.approx(ref["metametric"], abs=1e-4)  # z is held at step 10 there too
