"""WOSAC submission protos: the shared official sample parses and validates; export -> parse back."""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np
import pytest

from grbo.data import womd_proto as P
from grbo.data.submission import (
    SubmissionMetadata,
    build_submission,
    logged_trajectories,
    read_submission,
    required_object_ids,
    rollouts_array,
    scenario_rollouts,
    validate_scenario_rollouts,
    write_submission,
)
from grbo.data.womd import read_scenarios
from grbo.errors import DataError

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
pytestmark = pytest.mark.skipif(
    not (WOMD / "test_submission.binproto").exists(), reason="shared WOMD data absent"
)
META = SubmissionMetadata(
    account_name="someone@example.com",
    unique_method_name="grbo-test",
    num_model_parameters="7M",
    authors=["A. Author"],
    affiliation="Lab",
)


@pytest.fixture(scope="module")
def scenes() -> dict:
    return {s.scenario_id[0]: s for s in read_scenarios(WOMD)}


def test_official_sample_parses_and_validates(scenes):
    (sub,) = read_submission(WOMD / "test_submission.binproto")
    assert sub.submission_type == P.SIM_AGENTS_SUBMISSION
    assert len(sub.scenario_rollouts) == 1
    sr = sub.scenario_rollouts[0]
    assert sr.scenario_id == "637f20cafde22ff8"
    ids, arr = rollouts_array(sr)
    assert arr.shape == (32, 50, 80, 4) and np.isfinite(arr).all()
    scn = scenes["637f20cafde22ff8"]
    assert sorted(ids) == sorted(required_object_ids(scn)) and len(required_object_ids(scn)) == 50
    validate_scenario_rollouts(sr, scn)
    # the sample's first step is near the logged pose at step 10 (within a few metres)
    idx = {int(o): k for k, o in enumerate(scn.agents.object_id[0].tolist())}
    xy10 = scn.agents.xyz[0, [idx[i] for i in ids], 10, :2].numpy()
    assert np.median(np.linalg.norm(arr[:, :, 0, :2] - xy10[None], axis=-1)) < 5.0


def test_export_and_parse_back(scenes, tmp_path):
    items = [(scenario_rollouts(s, logged_trajectories(s)), s) for s in scenes.values()]
    archive = write_submission(tmp_path, items, META, per_shard=5)
    with tarfile.open(archive) as tar:
        names = sorted(tar.getnames())
    assert names == [f"submission.binproto-{k:05d}-of-00004" for k in range(4)]
    subs = read_submission(archive)
    assert [len(s.scenario_rollouts) for s in subs] == [5, 5, 5, 2]
    assert subs[0].account_name == META.account_name and list(subs[0].authors) == ["A. Author"]
    assert subs[0].num_model_parameters == "7M" and subs[0].uses_lidar_data is False
    back = {sr.scenario_id: sr for s in subs for sr in s.scenario_rollouts}
    for sid, scn in scenes.items():
        ids, arr = rollouts_array(back[sid])
        assert ids == required_object_ids(scn)
        assert np.array_equal(arr, logged_trajectories(scn).numpy())
        validate_scenario_rollouts(back[sid], scn)
    assert len(read_submission(tmp_path)) == 4  # the shard files also parse directly


def test_xy_heading_rollouts_get_current_z(scenes):
    scn = scenes["637f20cafde22ff8"]
    traj = logged_trajectories(scn)[..., [0, 1, 3]]
    ids, arr = rollouts_array(scenario_rollouts(scn, traj))
    z10 = scn.agents.xyz[0][scn.agents.sim_mask[0], 10, 2].numpy()
    assert np.array_equal(arr[3, :, 17, 2], z10)


def test_shape_rules_reject(scenes):
    scn = scenes["637f20cafde22ff8"]
    traj = logged_trajectories(scn)
    with pytest.raises(DataError, match="31 joint scenes, expected exactly 32"):
        validate_scenario_rollouts(scenario_rollouts(scn, traj[:31]), scn)
    ids = required_object_ids(scn)
    with pytest.raises(DataError, match=r"sim agents \[\d+\] are missing"):
        validate_scenario_rollouts(scenario_rollouts(scn, traj[:, 1:], ids[1:]), scn)
    bad_ids = [999999] + ids[1:]
    with pytest.raises(DataError, match="object 999999 is not a sim agent"):
        validate_scenario_rollouts(scenario_rollouts(scn, traj, bad_ids), scn)
    sr = scenario_rollouts(scn, traj)
    del sr.joint_scenes[4].simulated_trajectories[2].heading[-1]
    with pytest.raises(DataError, match="joint scene 4.*heading has 79 values, expected 80"):
        validate_scenario_rollouts(sr, scn)
    nan = traj.clone()
    nan[0, 0, 5, 0] = float("nan")
    with pytest.raises(DataError, match="NaN"):
        validate_scenario_rollouts(scenario_rollouts(scn, nan), scn)
    with pytest.raises(DataError, match="num_model_parameters"):
        build_submission([], SubmissionMetadata("a@b.c", "m", "seven million"))
    with pytest.raises(DataError, match="account_name"):
        SubmissionMetadata("", "m", "7M").validate()
