"""WOSAC metrics against the official outputs (``../shared/testvectors/wosac``): every case and
config, every scene field, and every feature and per-element log-likelihood."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wosac_vectors import CASES, CONFIGS, load_case, require_vectors, scenario_from_export

from grbo.metrics import realism
from grbo.metrics.features import prepare_context

LIKELIHOOD_FIELDS = [f"{n}_likelihood" for n in realism.FEATURE_NAMES]
BUCKET_FIELDS = ["realism_meta_metric", "kinematic_metrics", "interactive_metrics", "map_based_metrics"]
RATE_FIELDS = ["simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate"]
FEATURE_TOL = {
    "linear_speed": 1e-3,
    "angular_speed": 1e-3,
    "linear_acceleration": 1e-2,
    "angular_acceleration": 1e-2,
    "distance_to_nearest_object": 2e-3,
    "distance_to_road_edge": 2e-3,
}
BOOL_FEATURES = ["collision_per_step", "offroad_per_step", "traffic_light_violation_per_step"]


@pytest.fixture(scope="module")
def scene():
    require_vectors()
    scn = scenario_from_export()
    return scn, prepare_context(scn)


@pytest.fixture(scope="module")
def computed(scene):
    scn, ctx = scene
    out = {}
    for case in CASES:
        ro, meta, feats = load_case(case)
        res = {
            cfg: realism.wosac_metrics(scn, ro, short, ctx=ctx, return_features=True)
            for cfg, short in CONFIGS.items()
        }
        out[case] = (res, meta, feats)
    return out


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("config", list(CONFIGS))
def test_scene_metrics_match_official(computed, case, config):
    res, meta, _ = computed[case]
    ours, ref = res[config], meta["metrics"][config]
    sam, ref_sam = ours["sim_agent_metrics"], ref["sim_agent_metrics"]
    assert sam["scenario_id"] == ref_sam["scenario_id"] == "637f20cafde22ff8"
    assert set(sam) == set(ref_sam) and set(ours["bucketed_metrics"]) == set(ref["bucketed_metrics"])
    for k in ["metametric", *LIKELIHOOD_FIELDS]:
        assert sam[k] == pytest.approx(ref_sam[k], abs=1e-4), k
    for k in ["average_displacement_error", "min_average_displacement_error"]:
        assert sam[k] == pytest.approx(ref_sam[k], rel=1e-5), k
    for k in RATE_FIELDS:
        assert sam[k] == ref_sam[k], k
        assert ours["bucketed_metrics"][k] == ref["bucketed_metrics"][k], k
    for k in BUCKET_FIELDS:
        assert ours["bucketed_metrics"][k] == pytest.approx(ref["bucketed_metrics"][k], abs=1e-4), k
    assert ours["bucketed_metrics"]["min_ade"] == pytest.approx(ref["bucketed_metrics"]["min_ade"], rel=1e-5)


def test_golden_test_submission_values(computed):
    """The README's exact 2025 values for the official test submission."""
    sam = computed["waymo_test_submission"][0]["challenge_2025_sim_agents"]["sim_agent_metrics"]
    assert sam["metametric"] == pytest.approx(0.2582400143146515, abs=1e-5)
    assert sam["linear_speed_likelihood"] == pytest.approx(0.6471468210220337, abs=1e-5)
    assert sam["simulated_collision_rate"] == 0.6875 and sam["simulated_offroad_rate"] == 0.265625


def _compare_float(name, ours, ref, mask, tol):
    assert ours.shape == ref.shape, name
    assert np.array_equal(np.isnan(ours), np.isnan(ref)), f"{name}: NaN positions differ"
    m = np.broadcast_to(mask, ref.shape) & ~np.isnan(ref)
    diff = np.abs(ours[m] - ref[m])
    assert diff.size == 0 or diff.max() <= tol, f"{name}: max diff {diff.max()} > {tol}"


@pytest.mark.parametrize("case", CASES)
def test_features_match_official(computed, case):
    res, meta, feats = computed[case]
    log, sim = res["challenge_2025_sim_agents"]["features"]
    assert log.object_id.tolist() == meta["evaluated_object_ids"] == feats["log_object_id"].tolist()
    for src, f in (("log", log), ("sim", sim)):
        arr = f.to_numpy()
        mask = feats["mask_valid"][None]
        assert np.array_equal(arr["valid"], feats[f"{src}_valid"])
        assert np.array_equal(arr["object_type"], feats[f"{src}_object_type"])
        _compare_float(
            f"{src} ade",
            arr["average_displacement_error"],
            feats[f"{src}_average_displacement_error"],
            True,
            1e-4,
        )
        for name, tol in FEATURE_TOL.items():
            _compare_float(f"{src} {name}", arr[name], feats[f"{src}_{name}"], mask, tol)
        for name in BOOL_FEATURES:
            assert np.array_equal(arr[name] & mask, feats[f"{src}_{name}"] & mask), f"{src} {name}"
        ttc, ref = arr["time_to_collision"], feats[f"{src}_time_to_collision"]
        m = np.broadcast_to(mask, ref.shape)
        assert np.mean(np.abs(ttc[m] - ref[m]) <= 1e-2) >= 0.99, f"{src} time_to_collision"


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("config", ["challenge_2025_sim_agents", "waymo_unit_test_config"])
def test_log_likelihoods_match_official(computed, case, config):
    res, _, feats = computed[case]
    log, sim = res[config]["features"]
    ll = realism.log_likelihoods(realism.get_config(CONFIGS[config]), log, sim)
    prefix = "loglik_" if config.startswith("challenge") else "loglik_unit_test_config_"
    speed_mask, accel_mask = feats["mask_speed"], feats["mask_acceleration"]
    masks = {
        "linear_speed": speed_mask,
        "angular_speed": speed_mask,
        "linear_acceleration": accel_mask,
        "angular_acceleration": accel_mask,
        "distance_to_nearest_object": feats["mask_valid"],
        "distance_to_road_edge": feats["mask_valid"],
        "time_to_collision": feats["mask_vehicle_valid"],
    }
    for name in realism.FEATURE_NAMES:
        ours, ref = ll[name].numpy(), feats[prefix + name]
        mask = masks.get(name, np.ones(ref.shape, bool))
        assert np.abs(ours[mask] - ref[mask]).max() <= 1e-4, name
    # The README's recipe: likelihood = exp(pooled mean) reproduces the JSON values.
    sam = res[config]["sim_agent_metrics"]
    ref_ls = math.exp(feats[prefix + "linear_speed"][speed_mask].mean())
    assert sam["linear_speed_likelihood"] == pytest.approx(ref_ls, abs=1e-5)


def test_indications_match_official(computed):
    _, _, feats = computed["bad"]
    log, sim = computed["bad"][0]["challenge_2025_sim_agents"]["features"]
    valid = log.valid
    assert np.array_equal((sim.collision_per_step & valid).any(-1).numpy(), feats["sim_collision_indication"])
    assert np.array_equal((sim.offroad_per_step & valid).any(-1).numpy(), feats["sim_offroad_indication"])
    veh = (log.object_type[0] == 1)[:, None]
    tl = (sim.traffic_light_violation_per_step & valid & veh).any(-1).numpy()
    assert np.array_equal(tl, feats["sim_traffic_light_violation"])
    assert feats["sim_traffic_light_violation"].any()  # the bad case has red-light violations


def test_aggregate_is_the_mean_of_scenes(computed):
    rows = [computed[c][0]["challenge_2025_sim_agents"] for c in CASES]
    agg = realism.aggregate(rows, "2025")
    mm = np.mean([r["sim_agent_metrics"]["metametric"] for r in rows])
    assert agg["num_scenes"] == 4
    assert agg["sim_agent_metrics"]["metametric"] == pytest.approx(mm, abs=1e-7)
    assert agg["bucketed_metrics"]["realism_meta_metric"] == agg["sim_agent_metrics"]["metametric"]
