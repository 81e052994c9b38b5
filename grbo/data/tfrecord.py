"""TFRecord framing without TensorFlow: masked CRC-32C (numpy, table driven), reading, indexing
and atomic writing.

A record is ``uint64 length`` (little endian), ``uint32 masked_crc32c(length bytes)``, the
``length`` data bytes and ``uint32 masked_crc32c(data)``. Masking is
``((crc >> 15) | (crc << 17)) + 0xA282EAD8`` modulo 2**32.

CRC-32C speed: the CRC register update is linear over GF(2), so a long buffer is cut into many
equal chunks whose CRCs are computed side by side with numpy (one 4-byte word per step, two
65536-entry tables), then combined with precomputed "shift by 2**k zero bytes" operators in a
log-depth tree. A 1 MB record takes about a millisecond on one core.
"""

from __future__ import annotations

import os
import struct
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from grbo.errors import DataError
from grbo.fsutil import usual_permissions

_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected
_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_SMALL = 2048  # bytes below which the plain byte loop is faster than the chunked numpy path


def _byte_table() -> np.ndarray:
    r = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        r = np.where(r & 1, (r >> 1) ^ np.uint32(_POLY), r >> 1).astype(np.uint32)
    return r


_T8 = _byte_table()  # [256] uint32: one byte step on a register whose low byte is the index
_T8_LIST = [int(v) for v in _T8]


def _zero_steps(reg: np.ndarray, nbytes: int) -> np.ndarray:
    """Advance registers ``reg`` [N] uint32 over ``nbytes`` zero bytes (byte at a time)."""
    for _ in range(nbytes):
        reg = (reg >> np.uint32(8)) ^ _T8[reg & np.uint32(0xFF)]
    return reg


# One 4-byte word step: register r (after xor with the word) -> _W_LO[r & 0xffff] ^ _W_HI[r >> 16].
_W_LO = _zero_steps(np.arange(65536, dtype=np.uint32), 4)
_W_HI = _zero_steps(np.arange(65536, dtype=np.uint32) << np.uint32(16), 4)

# _SHIFT[k]: [4, 256] byte tables of the linear map "advance over 2**k zero bytes".
_SHIFT: list[np.ndarray] = []


def _tables_from_basis(basis: np.ndarray) -> np.ndarray:
    """32 images of the unit vectors -> [4, 256] byte tables of the linear map."""
    v = np.arange(256, dtype=np.uint32)
    out = np.zeros((4, 256), dtype=np.uint32)
    for k in range(4):
        for bit in range(8):
            out[k] ^= np.where((v >> np.uint32(bit)) & 1, basis[8 * k + bit], np.uint32(0)).astype(np.uint32)
    return out


def _apply(tables: np.ndarray, reg: np.ndarray) -> np.ndarray:
    """Apply a linear map given as [4, 256] byte tables to registers [N] uint32."""
    m = np.uint32(0xFF)
    return (
        tables[0][reg & m]
        ^ tables[1][(reg >> np.uint32(8)) & m]
        ^ tables[2][(reg >> np.uint32(16)) & m]
        ^ tables[3][reg >> np.uint32(24)]
    )


def _shift_tables(k: int) -> np.ndarray:
    """[4, 256] tables of 'advance over 2**k zero bytes' (computed once, by squaring)."""
    while len(_SHIFT) <= k:
        unit = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
        if not _SHIFT:
            basis = _zero_steps(unit, 1)
        else:
            prev = _SHIFT[-1]
            basis = _apply(prev, _apply(prev, unit))
        _SHIFT.append(_tables_from_basis(basis))
    return _SHIFT[k]


def _shift_scalar(reg: int, nbytes: int) -> int:
    """Advance one register over ``nbytes`` zero bytes in O(log nbytes)."""
    arr = np.array([reg], dtype=np.uint32)
    k = 0
    while nbytes:
        if nbytes & 1:
            arr = _apply(_shift_tables(k), arr)
        nbytes >>= 1
        k += 1
    return int(arr[0])


def _raw_small(reg: int, data: bytes | memoryview) -> int:
    t = _T8_LIST
    for b in bytes(data):
        reg = (reg >> 8) ^ t[(reg ^ b) & 0xFF]
    return reg


def _raw_large(data: bytes | memoryview) -> int:
    """CRC register update from 0 over ``data`` (no pre/post conditioning), chunked numpy."""
    n = len(data)
    words = 32  # words per chunk (a power of two); 16..64 are about equally fast
    chunk = 4 * words
    nchunks = 1 << max(0, (-(-n // chunk) - 1).bit_length())  # power of two >= ceil(n / chunk)
    pad = nchunks * chunk - n  # zero bytes in front: no effect on a register that starts at 0
    buf = np.zeros(nchunks * chunk, dtype=np.uint8)
    buf[pad:] = np.frombuffer(data, dtype=np.uint8)
    w = np.ascontiguousarray(buf.view("<u4").reshape(nchunks, words).T)  # [words, nchunks]
    reg = np.zeros(nchunks, dtype=np.uint32)
    r, lo16 = np.empty_like(reg), np.empty_like(reg)
    mask, sh = np.uint32(0xFFFF), np.uint32(16)
    for j in range(words):
        np.bitwise_xor(reg, w[j], out=r)
        np.bitwise_and(r, mask, out=lo16)
        np.right_shift(r, sh, out=r)
        np.take(_W_LO, lo16, out=reg)
        np.take(_W_HI, r, out=lo16)
        np.bitwise_xor(reg, lo16, out=reg)
    level = chunk.bit_length() - 1  # chunk = 2**level bytes
    while reg.size > 1:
        reg = _apply(_shift_tables(level), reg[0::2]) ^ reg[1::2]
        level += 1
    return int(reg[0])


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of ``data`` as an unsigned 32-bit int (``crc32c(b"123456789") ==
    0xE3069283``)."""
    n = len(data)
    if n < _SMALL:
        return _raw_small(0xFFFFFFFF, data) ^ 0xFFFFFFFF
    raw = _raw_large(data) ^ _shift_scalar(0xFFFFFFFF, n)
    return raw ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """The TFRecord masked CRC-32C of ``data``."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class Record:
    """One TFRecord record: its index in the file, the byte offset of its header, its payload."""

    index: int
    offset: int
    data: bytes


def _where(path: str | os.PathLike, index: int, offset: int) -> str:
    return f"{path}: record {index} at byte offset {offset}"


def _read_header(
    f: BinaryIO, path: str | os.PathLike, index: int, offset: int, file_size: int, check_crc: bool
) -> int | None:
    """Read a record header; returns the payload length, None at a clean end of file."""
    head = f.read(_HEADER.size)
    if not head:
        return None
    if len(head) < _HEADER.size:
        raise DataError(
            f"{_where(path, index, offset)}: truncated record header ({len(head)} of {_HEADER.size} bytes)"
        )
    length, length_crc = _HEADER.unpack(head)
    if check_crc and masked_crc32c(head[:8]) != length_crc:
        raise DataError(
            f"{_where(path, index, offset)}: length CRC mismatch (not a TFRecord file, or corrupted)"
        )
    if offset + _HEADER.size + length + _FOOTER.size > file_size:
        raise DataError(
            f"{_where(path, index, offset)}: truncated record: header says {length} data "
            f"bytes but the file ends {file_size - offset - _HEADER.size} bytes later"
        )
    return length


def iter_records(path: str | os.PathLike, *, check_crc: bool = True, start: int = 0) -> Iterator[Record]:
    """Records of one TFRecord file in order, from byte offset ``start`` (a record boundary).

    Raises DataError (naming file, record index and byte offset) on a CRC mismatch or truncation.
    Record indices count from the start offset's record as 0 unless ``start == 0``.
    """
    size = os.path.getsize(path)
    with open(path, "rb", buffering=1 << 20) as f:
        f.seek(start)
        index, offset = 0, start
        while True:
            length = _read_header(f, path, index, offset, size, check_crc)
            if length is None:
                return
            data = f.read(length)
            (data_crc,) = _FOOTER.unpack(f.read(_FOOTER.size))
            if check_crc and masked_crc32c(data) != data_crc:
                raise DataError(f"{_where(path, index, offset)}: data CRC mismatch (corrupted record)")
            yield Record(index, offset, data)
            offset += _HEADER.size + length + _FOOTER.size
            index += 1


def index_records(path: str | os.PathLike, *, check_crc: bool = True) -> np.ndarray:
    """Byte offsets [R] int64 of every record header in a file (reads only the headers)."""
    size = os.path.getsize(path)
    offsets = []
    with open(path, "rb") as f:
        offset, index = 0, 0
        while True:
            f.seek(offset)
            length = _read_header(f, path, index, offset, size, check_crc)
            if length is None:
                break
            offsets.append(offset)
            offset += _HEADER.size + length + _FOOTER.size
            index += 1
    return np.asarray(offsets, dtype=np.int64)


def read_record(
    path: str | os.PathLike,
    offset: int,
    *,
    index: int = -1,
    check_crc: bool = True,
    f: BinaryIO | None = None,
) -> bytes:
    """Payload of the record whose header starts at ``offset`` (``f``: an already open file)."""
    own = f is None
    if own:
        f = open(path, "rb")  # noqa: SIM115
    try:
        size = os.fstat(f.fileno()).st_size
        f.seek(offset)
        length = _read_header(f, path, index, offset, size, check_crc)
        if length is None:
            raise DataError(f"{_where(path, index, offset)}: offset is at the end of the file")
        data = f.read(length)
        (data_crc,) = _FOOTER.unpack(f.read(_FOOTER.size))
        if check_crc and masked_crc32c(data) != data_crc:
            raise DataError(f"{_where(path, index, offset)}: data CRC mismatch (corrupted record)")
        return data
    finally:
        if own:
            f.close()


def frame_record(data: bytes) -> bytes:
    """The framed bytes of one record."""
    head = struct.pack("<Q", len(data))
    return head + _FOOTER.pack(masked_crc32c(head)) + data + _FOOTER.pack(masked_crc32c(data))


class AtomicRecordWriter:
    """Streams records into a temporary file beside ``path``; ``close()`` renames it into place
    (so readers never see a half-written shard). Use as a context manager; on an exception the
    temporary file is removed and ``path`` is left untouched."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        self._f = os.fdopen(fd, "wb")
        self.offsets: list[int] = []
        self._pos = 0

    def write(self, data: bytes) -> int:
        """Append one record; returns its byte offset."""
        framed = frame_record(data)
        self._f.write(framed)
        self.offsets.append(self._pos)
        self._pos += len(framed)
        return self.offsets[-1]

    def close(self) -> Path:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        usual_permissions(self._tmp)
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._f.close()
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)

    def __enter__(self) -> AtomicRecordWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_records(path: str | os.PathLike, records: Iterable[bytes]) -> list[int]:
    """Write records to a TFRecord file atomically; returns their byte offsets."""
    with AtomicRecordWriter(path) as w:
        for r in records:
            w.write(r)
    return w.offsets
