"""``grbo export-wosac``: a real (untrained, tiny) checkpoint exported on real WOMD scenes and
parsed back; streaming shards equal the canonical serialization; failed rules name the scene."""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np
import pytest

from grbo.cli.cmd_export import export_rollouts, format_num_parameters
from grbo.cli.main import main
from grbo.data import womd_proto as P
from grbo.data.submission import (
    SubmissionMetadata,
    build_submission,
    logged_trajectories,
    read_submission,
    required_object_ids,
    rollouts_array,
    validate_scenario_rollouts,
)
from grbo.data.womd import read_scenarios
from grbo.errors import DataError

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
pytestmark = pytest.mark.skipif(
    not (WOMD / "test_submission.binproto").exists(), reason="shared WOMD data absent"
)
# three of the 17 real scenes with few agents, so the export stays fast on one core
FILES = [
    "gpudrive_bada21415c031740.tfrecord",
    "smart_1ce0b4bbd35a6ad1.tfrecord",
    "smart_1d71990efc3c6c0e.tfrecord",
]
META_ARGS = [
    "--account-name",
    "someone@example.com",
    "--method-name",
    "grbo-tiny",
    "--authors",
    "A. Author",
    "B. Author",
    "--affiliation",
    "Lab",
    "--description",
    "untrained test model",
    "--method-link",
    "https://example.com/grbo",
    "--uses-public-model-pretraining",
    "--num-model-parameters",
    "53K",
    "--acknowledge-complies-with-closed-loop-requirement",
]
META = SubmissionMetadata("someone@example.com", "grbo-test", "7M", authors=("A. Author",))


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> Path:
    """The shared tiny untrained checkpoint (tests/conftest.py)."""
    return tiny_checkpoint


@pytest.fixture(scope="module")
def scenes() -> dict:
    return {s.scenario_id[0]: s for s in read_scenarios([WOMD / f for f in FILES])}


def _export(checkpoint: Path, out: Path, *extra: str) -> int:
    return main(
        [
            "export-wosac",
            "--checkpoint",
            str(checkpoint),
            "--data",
            *[str(WOMD / f) for f in FILES],
            "--out",
            str(out),
            "--shard-size",
            "2",
            "--seed",
            "3",
            *META_ARGS,
            *extra,
        ]
    )


def test_export_real_scenes_parses_back(checkpoint, scenes, tmp_path, capsys):
    assert _export(checkpoint, tmp_path) == 0
    printed = capsys.readouterr().out
    archive = tmp_path / "submission.tar.gz"
    assert str(archive) in printed and "3 scene(s)" in printed
    with tarfile.open(archive) as tar:
        assert sorted(tar.getnames()) == [
            "submission.binproto-00000-of-00002",
            "submission.binproto-00001-of-00002",
        ]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "submission.binproto-00000-of-00002",
        "submission.binproto-00001-of-00002",
        "submission.tar.gz",
    ]
    subs = read_submission(archive)
    assert [len(s.scenario_rollouts) for s in subs] == [2, 1]
    for sub in subs:
        assert sub.submission_type == P.SIM_AGENTS_SUBMISSION
        assert (sub.account_name, sub.unique_method_name) == ("someone@example.com", "grbo-tiny")
        assert list(sub.authors) == ["A. Author", "B. Author"] and sub.affiliation == "Lab"
        assert sub.description == "untrained test model" and sub.method_link == "https://example.com/grbo"
        assert sub.num_model_parameters == "53K"
        assert (sub.uses_lidar_data, sub.uses_camera_data, sub.uses_public_model_pretraining) == (
            False,
            False,
            True,
        )
        assert sub.acknowledge_complies_with_closed_loop_requirement is True
    back = {sr.scenario_id: sr for s in subs for sr in s.scenario_rollouts}
    assert sorted(back) == sorted(scenes)
    for sid, scn in scenes.items():
        sr = back[sid]
        validate_scenario_rollouts(sr, scn)
        assert len(sr.joint_scenes) == 32
        assert all(
            len(t.center_x) == 80 and len(t.heading) == 80
            for js in sr.joint_scenes
            for t in js.simulated_trajectories
        )
        ids, arr = rollouts_array(sr)
        valid10 = scn.agents.object_id[0][scn.agents.valid[0, :, 10]].tolist()
        assert ids == required_object_ids(scn) == valid10 and len(ids) > 0
        assert arr.shape == (32, len(ids), 80, 4) and np.isfinite(arr).all()
        # step 11 is one 0.1 s step (of any token, at most ~50 m/s) from the logged pose at step 10;
        # z is the logged z at step 10
        pos10 = scn.agents.xyz[0][scn.agents.valid[0, :, 10]][:, 10].numpy()
        step = np.linalg.norm(arr[:, :, 0, :2] - pos10[None, :, :2], axis=-1)
        assert np.median(step) < 1.5 and step.max() < 8.0
        assert np.allclose(arr[..., 2], pos10[None, :, None, 2])
        assert np.ptp(arr[:, :, -1, :2], axis=0).max() > 0.1  # the 32 rollouts are sampled, not copies
    # every shard is byte-identical to the canonical serialization of the whole message
    for k, sub in enumerate(subs):
        shard = tmp_path / f"submission.binproto-{k:05d}-of-00002"
        assert shard.read_bytes() == sub.SerializeToString()


def test_refuses_to_mix_with_an_existing_submission_and_bad_flags(checkpoint, tmp_path, capsys):
    (tmp_path / "submission.binproto-00000-of-00009").write_bytes(b"old")
    assert _export(checkpoint, tmp_path, "--max-scenes", "1") == 2
    assert "already holds a submission" in capsys.readouterr().err
    assert _export(checkpoint, tmp_path / "r16", "--rollouts", "16") == 2
    assert "exactly 32" in capsys.readouterr().err
    args = [a for a in META_ARGS if a != "--acknowledge-complies-with-closed-loop-requirement"]
    rc = main(
        [
            "export-wosac",
            "--checkpoint",
            str(checkpoint),
            "--data",
            str(WOMD / FILES[0]),
            "--out",
            str(tmp_path / "ack"),
            *args,
        ]
    )
    assert (
        rc == 2
        and "--acknowledge-complies-with-closed-loop-requirement is required" in capsys.readouterr().err
    )
    rc = _export(checkpoint, tmp_path / "np", "--num-model-parameters", "lots")
    assert rc == 2 and "num_model_parameters 'lots'" in capsys.readouterr().err
    assert not (tmp_path / "r16").exists() and not (tmp_path / "ack").exists()


def test_overwrite_replaces_an_older_submission_and_counts_parameters(checkpoint, tmp_path):
    from grbo.model.checkpoint import load_policy

    (tmp_path / "submission.binproto-00000-of-00009").write_bytes(b"old")
    meta = [a for a in META_ARGS if a not in ("--num-model-parameters", "53K")]
    argv = ["export-wosac", "--checkpoint", str(checkpoint), "--data", str(WOMD / FILES[0])]
    assert main([*argv, "--out", str(tmp_path), "--overwrite", *meta]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["submission.binproto-00000-of-00001", "submission.tar.gz"]
    (sub,) = read_submission(tmp_path)
    n = sum(p.numel() for p in load_policy(checkpoint)[0].parameters())
    assert 10_000 < n < 100_000 and sub.num_model_parameters == format_num_parameters(n)


def _arrays(scn, traj: np.ndarray) -> dict:
    return {
        "x": traj[..., 0],
        "y": traj[..., 1],
        "z": traj[..., 2],
        "heading": traj[..., 3],
        "object_ids": np.asarray(required_object_ids(scn)),
    }


def test_failed_rule_names_the_scene_and_writes_nothing(tmp_path):
    scenes = list(read_scenarios(WOMD))
    bad_id = scenes[4].scenario_id[0]

    def items():
        for i, scn in enumerate(scenes):
            traj = logged_trajectories(scn).numpy().copy()
            if i == 4:
                traj[7, 0, 33, 1] = np.nan
            yield scn, _arrays(scn, traj)

    with pytest.raises(DataError, match=rf"scene 5 \({bad_id}\).*joint scene 7.*center_y holds NaN"):
        export_rollouts(items(), tmp_path, META, shard_size=2)
    assert list(tmp_path.iterdir()) == []  # neither shards written so far nor the staging folder

    scn = scenes[0]
    short = logged_trajectories(scn, 31).numpy()
    with pytest.raises(
        DataError, match=rf"scene 1 \({scn.scenario_id[0]}\).*31 joint scenes, expected exactly 32"
    ):
        export_rollouts([(scn, _arrays(scn, short))], tmp_path, META)
    missing = _arrays(scn, logged_trajectories(scn).numpy()[:, 1:])
    missing["object_ids"] = missing["object_ids"][1:]
    with pytest.raises(
        DataError,
        match=rf"{scn.scenario_id[0]}.*sim agents \[{required_object_ids(scn)[0]}\] "
        r"are missing",
    ):
        export_rollouts([(scn, missing)], tmp_path, META)
    twice = [(scn, _arrays(scn, logged_trajectories(scn).numpy()))] * 2
    with pytest.raises(DataError, match="appears twice"):
        export_rollouts(twice, tmp_path, META)
    assert list(tmp_path.iterdir()) == []


def test_streamed_logged_submission_equals_canonical_bytes(tmp_path):
    scenes = list(read_scenarios(WOMD))
    items = ((s, _arrays(s, logged_trajectories(s).numpy())) for s in scenes)
    w = export_rollouts(items, tmp_path, META, shard_size=5)
    assert w.scenes == 17 and [p.name for p in w.shards][-1] == "submission.binproto-00003-of-00004"
    subs = read_submission(tmp_path / "submission.tar.gz")
    assert [len(s.scenario_rollouts) for s in subs] == [5, 5, 5, 2]
    for shard, sub in zip(w.shards, subs):
        assert shard.read_bytes() == build_submission(sub.scenario_rollouts, META).SerializeToString()
    for s, sr in zip(scenes, (sr for sub in subs for sr in sub.scenario_rollouts)):
        assert np.array_equal(rollouts_array(sr)[1], logged_trajectories(s).numpy())


def test_shared_official_sample_parses_with_the_same_schema():
    (sub,) = read_submission(WOMD / "test_submission.binproto")
    assert sub.submission_type == P.SIM_AGENTS_SUBMISSION
    (sr,) = sub.scenario_rollouts
    (scn,) = list(read_scenarios(WOMD / "wod_637f20cafde22ff8.tfrecord"))
    validate_scenario_rollouts(sr, scn)
    ids, arr = rollouts_array(sr)
    assert sr.scenario_id == "637f20cafde22ff8" and arr.shape == (32, 50, 80, 4)
    assert sorted(ids) == sorted(required_object_ids(scn))
    # re-encoding with grbo's schema gives back the same bytes: no field is lost or renamed
    assert sub.SerializeToString() == (WOMD / "test_submission.binproto").read_bytes()


def test_format_num_parameters():
    assert [format_num_parameters(n) for n in (500, 53_196, 1_161_216, 999_600, 7_000_000_000)] == [
        "0.5K",
        "53.2K",
        "1.16M",
        "1M",
        "7B",
    ]
