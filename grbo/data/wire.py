"""Bulk decoding and encoding of many small fixed-layout protobuf messages with numpy.

WOMD scenes hold thousands of ``ObjectState`` and ``MapPoint`` messages whose fields are all
fixed-width (double, float) or one-byte varints (bool). Serialized by the same writer, such
messages have a handful of distinct layouts (same tags at the same offsets). ``decode_fixed``
groups the byte strings by length, reads each group's layout from its first member, checks every
member against it in one vectorised comparison and then reads each field column as a strided
numpy view. Members that do not fit (a multi-byte varint, an unknown field, another field order)
fall back to the protobuf parser, so the result is always what the parser would give.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Per field number: (output column, kind) with kind "d" (double), "f" (float) or "b" (bool).
FieldSpec = dict[int, tuple[int, str]]

_WIRE = {"d": (1, 8), "f": (5, 4), "b": (0, 1)}  # kind -> (wire type, value bytes)


def _layout(row: bytes, spec: FieldSpec) -> list[tuple[int, int, int, str]] | None:
    """(tag offset, tag byte, column, kind) for each field of ``row``, None if not fixed layout."""
    out, pos, n = [], 0, len(row)
    while pos < n:
        tag = row[pos]
        entry = spec.get(tag >> 3) if tag < 0x80 else None
        if entry is None:
            return None
        col, kind = entry
        wire, size = _WIRE[kind]
        if tag & 7 != wire or pos + 1 + size > n or (kind == "b" and row[pos + 1] >= 0x80):
            return None
        out.append((pos, tag, col, kind))
        pos += 1 + size
    return out


def _fallback(item: bytes, cls: type, names: Sequence[str]) -> list[float]:
    msg = cls.FromString(item)
    return [float(getattr(msg, name)) for name in names]


def decode_fixed(items: Sequence[bytes], spec: FieldSpec, cls: type, names: Sequence[str]) -> np.ndarray:
    """Decode serialized messages into an [N, C] float64 array (unset fields read 0).

    items: N serialized messages of protobuf class ``cls``; spec maps field numbers to columns;
    names: the C field names in column order (used by the protobuf fallback).
    """
    n, ncols = len(items), len(names)
    out = np.zeros((n, ncols), dtype=np.float64)
    if n == 0:
        return out
    lens = np.fromiter(map(len, items), dtype=np.int64, count=n)
    if (lens == lens[0]).all():  # one length (e.g. all map points): no reordering needed
        order = np.arange(n)
        blob = np.frombuffer(b"".join(items), dtype=np.uint8)
    else:
        order = np.argsort(lens, kind="stable")
        blob = np.frombuffer(b"".join([items[i] for i in order.tolist()]), dtype=np.uint8)
    sorted_lens = lens[order]
    bounds = np.flatnonzero(np.diff(sorted_lens)) + 1
    starts = np.concatenate([[0], bounds]).tolist()
    ends = np.concatenate([bounds, [n]]).tolist()
    byte_pos = 0
    for s, e in zip(starts, ends):
        length = int(sorted_lens[s])
        rows = order[s:e]
        mat = blob[byte_pos : byte_pos + length * (e - s)].reshape(e - s, length)  # [rows, length] bytes
        byte_pos += length * (e - s)
        if length == 0:
            continue
        layout = _layout(bytes(mat[0]), spec)
        ok = np.zeros(e - s, dtype=bool) if layout is None else np.ones(e - s, dtype=bool)
        if layout is not None:
            for pos, tag, _col, kind in layout:
                ok &= mat[:, pos] == tag
                if kind == "b":
                    ok &= mat[:, pos + 1] < 0x80
            all_ok = bool(ok.all())
            good, dst = (mat, rows) if all_ok else (mat[ok], rows[ok])
            block = np.empty((len(dst), len(layout)), dtype=np.float64)
            for c, (pos, _tag, _col, kind) in enumerate(layout):
                if kind == "b":
                    block[:, c] = good[:, pos + 1] != 0
                else:
                    size = _WIRE[kind][1]
                    raw = np.ascontiguousarray(good[:, pos + 1 : pos + 1 + size])
                    block[:, c] = raw.view("<f8" if kind == "d" else "<f4")[:, 0]
            cols = [col for _pos, _tag, col, _kind in layout]
            if all_ok and s == 0 and e == n and (rows == np.arange(n)).all() and len(set(cols)) == len(cols):
                out[:, cols] = block
            else:
                for c, col in enumerate(cols):  # a repeated field: the last value wins, as in protobuf
                    out[dst, col] = block[:, c]
        for r in rows[~ok].tolist():
            out[r] = _fallback(items[r], cls, names)
    return out


def encode_fixed(values: np.ndarray, fields: Sequence[tuple[int, str]]) -> list[bytes]:
    """Serialize N messages whose fields are all set: values [N, C] (column c is field
    ``fields[c] = (number, kind)``, written in that order) -> N byte strings of equal length."""
    names, formats, offsets, pos = [], [], [], 0
    for number, kind in fields:
        wire, size = _WIRE[kind]
        names += [f"t{number}", f"v{number}"]
        formats += ["u1", {"d": "<f8", "f": "<f4", "b": "u1"}[kind]]
        offsets += [pos, pos + 1]
        pos += 1 + size
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": pos})
    n = len(values)
    rec = np.zeros(n, dtype=dtype)
    for c, (number, kind) in enumerate(fields):
        rec[f"t{number}"] = (number << 3) | _WIRE[kind][0]
        rec[f"v{number}"] = values[:, c] != 0 if kind == "b" else values[:, c]
    buf = rec.tobytes()
    return [buf[i : i + pos] for i in range(0, n * pos, pos)]
