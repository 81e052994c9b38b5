"""Byte-offset index, random access, streaming, the prepared cache (resumable) and DataLoader use."""

from __future__ import annotations

import json
import os
from dataclasses import fields
from pathlib import Path

import pytest
import torch

from grbo.data.cache import decode_scene, encode_scene, load_index, prepare
from grbo.data.dataset import ScenarioDataset, ScenarioStream, load_scenarios
from grbo.data.womd import read_scenarios, write_scenarios

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
pytestmark = pytest.mark.skipif(not (WOMD / "manifest.json").exists(), reason="shared WOMD scenes absent")


def assert_same(a, b) -> None:
    assert a.scenario_id == b.scenario_id
    for group in ("agents", "map", "signals"):
        for f in fields(getattr(a, group)):
            assert torch.equal(getattr(getattr(a, group), f.name), getattr(getattr(b, group), f.name)), f.name


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> tuple[Path, list]:
    """The 17 scenes in 3 multi-record shards."""
    scenes = list(read_scenarios(sorted(WOMD.glob("*.tfrecord"))))
    d = tmp_path_factory.mktemp("shards")
    for k in range(3):
        write_scenarios(d / f"train.tfrecord-{k:05d}-of-00003", scenes[k::3])
    order = [s for k in range(3) for s in scenes[k::3]]
    return d, order


def test_index_and_random_access(shards, tmp_path):
    d, order = shards
    index_file = tmp_path / "idx.json"
    ds = ScenarioDataset(str(d / "train.tfrecord-*"), index_file=index_file)
    assert len(ds) == 17 and index_file.exists()
    assert ds.record_index.tolist() == [0, 1, 2, 3, 4, 5] * 2 + [0, 1, 2, 3, 4]
    for i in (16, 0, 7):
        assert_same(ds[i], order[i])
    assert_same(ds[-1], order[-1])
    ds2 = ScenarioDataset(d, index_file=index_file)  # reuses the saved index
    assert ds2.offsets.tolist() == ds.offsets.tolist()
    perm = ds.permutation(seed=3)
    assert sorted(perm.tolist()) == list(range(17)) and perm.tolist() == ds.permutation(seed=3).tolist()
    with pytest.raises(IndexError):
        ds[17]


def test_record_sizes_add_up_to_the_shards_and_follow_the_scene_sizes(shards):
    from grbo.train.data import scene_costs

    d, order = shards
    ds = ScenarioDataset(str(d / "train.tfrecord-*"))
    sizes = ds.record_sizes()
    assert sizes.sum() == sum(os.path.getsize(f) for f in ds.files) and (sizes > 0).all()
    assert scene_costs(ds) == [float(x) for x in sizes]
    agents = [float(s.agents.valid.sum()) for s in order]
    big, small = max(range(17), key=agents.__getitem__), min(range(17), key=agents.__getitem__)
    assert sizes[big] > 2 * sizes[small]  # the scene with most agent steps is far larger on disk


def test_loader_with_workers(shards):
    d, order = shards
    ds = ScenarioDataset(d)
    batches = list(ds.loader(batch_size=4, num_workers=2))
    assert [b.num_scenes for b in batches] == [4, 4, 4, 4, 1]
    assert [i for b in batches for i in b.scenario_id] == [s.scenario_id[0] for s in order]
    ids = [i for b in ds.loader(batch_size=5, shuffle=True, seed=1) for i in b.scenario_id]
    assert sorted(ids) == sorted(s.scenario_id[0] for s in order) and ids != [s.scenario_id[0] for s in order]


def test_stream_splits_shards_across_workers(shards):
    d, order = shards
    stream = ScenarioStream(d, shuffle=True, seed=0, buffer=4)
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=2)
    ids = [s.scenario_id[0] for s in loader]
    assert sorted(ids) == sorted(s.scenario_id[0] for s in order)


def test_encode_decode_exact(shards):
    _, order = shards
    for s in order[:5]:
        back = decode_scene(encode_scene(s))
        assert_same(s, back)
        assert back.extras["tracks_to_predict_difficulty"] == s.extras["tracks_to_predict_difficulty"]


def test_prepare_is_resumable_and_loadable(shards, tmp_path):
    d, order = shards
    out = tmp_path / "cache"
    index = prepare(str(d / "train.tfrecord-*"), out, workers=1, progress=False)
    assert index["num_scenes"] == 17 and index["converted"] == 3
    # remove one finished shard's sidecar: only that shard is redone
    first = out / "shards" / index["shards"][0]["file"]
    os.unlink(f"{first}.json")
    mtime_other = os.stat(out / "shards" / index["shards"][1]["file"]).st_mtime_ns
    index2 = prepare(str(d / "train.tfrecord-*"), out, workers=2, progress=False)
    assert index2["converted"] == 1 and index2["reused"] == 2 and index2["num_scenes"] == 17
    assert os.stat(out / "shards" / index["shards"][1]["file"]).st_mtime_ns == mtime_other
    assert not [p for p in (out / "shards").iterdir() if p.name.endswith(".tmp")]
    assert load_index(out)["num_shards"] == 3
    ds = ScenarioDataset(out)
    assert ds.is_cache and ds.scenario_ids == [s.scenario_id[0] for s in order]
    for i in (0, 9, 16):
        assert_same(ds[i], order[i])
    assert [s.scenario_id for s in load_scenarios(out)] == [s.scenario_id for s in order]
    stream_ids = [s.scenario_id[0] for s in ScenarioStream(out)]
    assert stream_ids == [s.scenario_id[0] for s in order]
    assert json.loads((out / "index.json").read_text())["format"] == "grbo-scene-cache"
