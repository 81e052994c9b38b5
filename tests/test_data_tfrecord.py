"""TFRecord framing, CRC-32C and the clear errors on bad input."""

from __future__ import annotations

import logging
import os
import random
import shutil
from pathlib import Path

import pytest

from grbo.data import tfrecord as tfr
from grbo.data.womd import read_scenarios
from grbo.errors import DataError

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"
SCENE = WOMD / "wod_637f20cafde22ff8.tfrecord"


def _crc_bytewise(data: bytes) -> int:
    reg = 0xFFFFFFFF
    for b in data:
        reg = (reg >> 8) ^ tfr._T8_LIST[(reg ^ b) & 0xFF]
    return reg ^ 0xFFFFFFFF


def test_crc32c_known_values():
    assert tfr.crc32c(b"123456789") == 0xE3069283
    assert tfr.crc32c(b"") == 0
    assert tfr.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 test vector: 32 zero bytes
    assert tfr.crc32c(b"\xff" * 32) == 0x62A8AB43


@pytest.mark.parametrize("n", [1, 2047, 2048, 4099, 65536, 300_001])
def test_chunked_crc_equals_bytewise(n):
    data = random.Random(n).randbytes(n)
    assert tfr.crc32c(data) == _crc_bytewise(data)


def test_write_index_read(tmp_path):
    payloads = [b"", b"a", os.urandom(5000), os.urandom(100)]
    path = tmp_path / "x.tfrecord"
    offsets = tfr.write_records(path, payloads)
    assert offsets == tfr.index_records(path).tolist()
    assert [r.data for r in tfr.iter_records(path)] == payloads
    assert tfr.read_record(path, offsets[2]) == payloads[2]
    assert os.path.getsize(path) == sum(len(p) + 16 for p in payloads)
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


@pytest.mark.skipif(not SCENE.exists(), reason="shared WOMD scenes absent")
def test_real_file_crcs_verify():
    rec = next(tfr.iter_records(SCENE))
    raw = SCENE.read_bytes()
    assert tfr.masked_crc32c(rec.data) == int.from_bytes(raw[-4:], "little")


def _corrupt(tmp_path: Path, name: str, fn) -> Path:
    path = tmp_path / name
    shutil.copy(SCENE, path)
    data = bytearray(path.read_bytes())
    path.write_bytes(bytes(fn(data)))
    return path


@pytest.mark.skipif(not SCENE.exists(), reason="shared WOMD scenes absent")
def test_bad_input_errors(tmp_path):
    def flip(d):
        d[5000] ^= 0x01
        return d

    cases = {
        "crc.tfrecord": (flip, "data CRC mismatch"),
        "trunc.tfrecord": (lambda d: d[: len(d) // 2], "truncated record"),
        "len.tfrecord": (lambda d: d[:3] + b"\x7f" + d[4:], "length CRC mismatch"),
        "short.tfrecord": (lambda d: d[:5], "truncated record header"),
    }
    for name, (fn, msg) in cases.items():
        path = _corrupt(tmp_path, name, fn)
        with pytest.raises(DataError, match=msg) as e:
            list(read_scenarios(path))
        assert str(path) in str(e.value) and "record 0 at byte offset 0" in str(e.value)
    garbage = tmp_path / "garbage.tfrecord"
    tfr.write_records(garbage, [b"\x12\x34" * 300])  # valid framing, not a Scenario
    with pytest.raises(DataError, match="not a Scenario"):
        list(read_scenarios(garbage))
    random_file = tmp_path / "random.tfrecord"
    random_file.write_bytes(random.Random(0).randbytes(4096))
    with pytest.raises(DataError, match="length CRC mismatch"):
        list(read_scenarios(random_file))


@pytest.mark.skipif(not SCENE.exists(), reason="shared WOMD scenes absent")
def test_skip_bad_counts_and_logs(tmp_path, caplog):
    good = tmp_path / "a_good.tfrecord"
    shutil.copy(SCENE, good)
    tfr.write_records(tmp_path / "b_garbage.tfrecord", [b"\x08\x01", SCENE.read_bytes()[12:-4]])
    stats: dict = {}
    with caplog.at_level(logging.WARNING):
        scenes = list(read_scenarios(tmp_path, skip_bad=True, stats=stats))
    assert len(scenes) == 2 and stats == {"read": 2, "skipped": 1}
    assert "b_garbage.tfrecord: record 0 at byte offset 0" in caplog.text


@pytest.mark.skipif(not SCENE.exists(), reason="shared WOMD scenes absent")
def test_nan_no_valid_and_short_scenes(tmp_path):
    from grbo.data import womd_proto as P

    raw = P.Scenario.FromString(next(tfr.iter_records(SCENE)).data)
    nan = P.Scenario()
    nan.CopyFrom(raw)
    st = nan.tracks[3].states[10]
    st.valid, st.center_x = True, float("nan")
    empty = P.Scenario()
    empty.CopyFrom(raw)
    for tr in empty.tracks:
        for s in tr.states:
            s.valid = False
    short = P.Scenario()
    short.CopyFrom(raw)  # a test-split scene: 11 steps of history only
    for tr in short.tracks:
        del tr.states[11:]
    del short.timestamps_seconds[11:]
    del short.dynamic_map_states[11:]
    path = tmp_path / "three.tfrecord"
    offsets = tfr.write_records(path, [x.SerializeToString() for x in (nan, empty, short)])
    with pytest.raises(
        DataError,
        match=rf"record 0 at byte offset 0: track 3 \(id {raw.tracks[3].id}\) "
        r"has NaN/inf at step 10",
    ):
        list(read_scenarios(path))
    stats: dict = {}
    (scn,) = list(read_scenarios(path, skip_bad=True, stats=stats))
    assert stats == {"read": 1, "skipped": 2}
    assert scn.agents.valid[0, :, 11:].sum() == 0 and scn.agents.valid[0, :, :11].sum() > 0
    assert scn.extras["offset"] == offsets[2] and scn.extras["record"] == 2
    from grbo.data.dataset import ScenarioDataset

    with pytest.raises(DataError, match=f"record 1 at byte offset {offsets[1]}: .* no valid agent state"):
        ScenarioDataset(path)[1]
