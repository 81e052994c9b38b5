"""Bulk fixed-layout protobuf decoding agrees with the protobuf parser on every odd layout."""

from __future__ import annotations

import random
import struct

import numpy as np

from grbo.data import womd_proto as P
from grbo.data.wire import decode_fixed, encode_fixed
from grbo.data.womd import _STATE_SPEC, STATE_NAMES


def _parsed(items: list[bytes]) -> np.ndarray:
    out = []
    for it in items:
        m = P.ObjectState.FromString(it)
        out.append([float(getattr(m, n)) for n in STATE_NAMES])
    return np.asarray(out)


def test_odd_layouts_match_protobuf():
    rng = random.Random(0)
    full = P.ObjectState(
        center_x=1.5,
        center_y=-2.25,
        center_z=0.125,
        length=4.5,
        width=1.75,
        height=1.5,
        heading=0.3,
        velocity_x=3.0,
        velocity_y=-1.0,
        valid=True,
    ).SerializeToString()
    reversed_order = b"".join(
        [b"\x58\x01", b"\x55" + struct.pack("<f", 2.0), b"\x11" + struct.pack("<d", 7.0)]
    )
    items = [
        full,
        b"\x58\x00",  # invalid only
        b"\x21" + struct.pack("<d", 1e-9) + b"\x58\x00",  # tiny z on an invalid state
        reversed_order,  # fields in reverse order
        b"\x58\x81\x00",  # valid as a 2-byte varint (= 1): fallback
        full + b"\x11" + struct.pack("<d", 99.0),  # a repeated field: the last value wins
        b"\x60\x05" + full,  # an unknown field 12
        b"",
    ]
    items += [
        P.ObjectState(center_x=rng.uniform(-1e4, 1e4), valid=rng.random() < 0.5).SerializeToString()
        for _ in range(50)
    ]
    rng.shuffle(items)
    got = decode_fixed(items, _STATE_SPEC, P.ObjectState, STATE_NAMES)
    np.testing.assert_array_equal(got, _parsed(items))


def test_encode_fixed_round_trip():
    values = np.random.default_rng(1).normal(size=(20, 10)) * 100
    values[:, 9] = 1
    fields = [(2 + i, "d" if i < 3 else ("b" if i == 9 else "f")) for i in range(10)]
    items = encode_fixed(values, fields)
    assert len({len(i) for i in items}) == 1 and len(items[0]) == 59
    back = decode_fixed(items, _STATE_SPEC, P.ObjectState, STATE_NAMES)
    np.testing.assert_array_equal(back, _parsed(items))
    np.testing.assert_array_equal(back[:, :3], values[:, :3])
    np.testing.assert_array_equal(back[:, 3:9], values[:, 3:9].astype(np.float32))
