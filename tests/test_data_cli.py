"""``grbo data`` subcommands end to end (in-process)."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import pytest
import torch

from grbo.cli.main import main
from grbo.data.womd import read_scenarios, scenario_from_bytes, scenario_to_bytes

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
needs_womd = pytest.mark.skipif(not (WOMD / "manifest.json").exists(), reason="shared WOMD scenes absent")


@needs_womd
def test_info_and_stats(capsys):
    assert main(["data", "info", str(WOMD / "wod_637f20cafde22ff8.tfrecord")]) == 0
    out = capsys.readouterr().out
    assert "1 records" in out and "637f20cafde22ff8" in out and "agents   83" in out and "sim  50" in out
    assert main(["data", "info", str(WOMD / "test_submission.binproto")]) == 0
    assert "32 joint scenes x 50 objects x 80 steps" in capsys.readouterr().out
    assert main(["data", "stats", str(WOMD / "wod_*.tfrecord"), "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["num_scenes"] == 2 and st["num_agents"] == 83 + 257
    assert st["log_offroad_share_vehicles"] == pytest.approx(26 / 259, abs=1e-4)  # parked cars, driveways


@needs_womd
def test_prepare_then_stats_on_cache(tmp_path, capsys):
    out = tmp_path / "cache"
    args = [
        "data",
        "prepare",
        "--input",
        str(WOMD / "smart_1*.tfrecord"),
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-progress",
    ]
    assert main(args) == 0
    assert "9 scenes in 9 shards (9 converted now, 0 already done" in capsys.readouterr().out
    assert main(args) == 0
    assert "(0 converted now, 9 already done" in capsys.readouterr().out
    assert main(["data", "stats", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["num_scenes"] == 9


def test_bad_input_is_one_clear_line(tmp_path, capsys):
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(b"not a tfrecord at all, just text")
    assert main(["data", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("grbo data: error:") and "record 0 at byte offset 0" in err and "Traceback" not in err
    )
    assert main(["data", "stats", str(tmp_path / "missing*.tfrecord")]) == 2
    assert "no file matches" in capsys.readouterr().err


def test_synth_writes_shards(tmp_path, capsys):
    pytest.importorskip("grbo.data.synth")
    out = tmp_path / "syn"
    assert (
        main(
            [
                "data",
                "synth",
                "--num",
                "3",
                "--seed",
                "5",
                "--out",
                str(out),
                "--per-shard",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    files = sorted(p.name for p in out.iterdir())
    assert files == ["synth.tfrecord-00000-of-00002", "synth.tfrecord-00001-of-00002"]
    scenes = list(read_scenarios(out))
    assert len(scenes) == 3 and len({s.scenario_id[0] for s in scenes}) == 3
    for s in scenes:
        s.validate()
        back = scenario_from_bytes(scenario_to_bytes(s))  # write -> read is a fixed point
        for group in ("agents", "map", "signals"):
            for f in fields(getattr(s, group)):
                assert torch.equal(getattr(getattr(s, group), f.name), getattr(getattr(back, group), f.name))
