"""The prepared scene cache: ``grbo data prepare --input GLOB --out DIR``.

Layout of DIR (designed for WOMD's ~487k training scenes in 1000 shards):

- ``shards/<input name>.grbc``: one cache shard per input shard, a TFRecord file (so framing and
  CRC-32C are those of ``grbo.data.tfrecord``) whose records are encoded scenes (below);
- ``shards/<input name>.grbc.json``: the shard's sidecar (source path, size and mtime, record
  offsets, scenario ids, skipped count), written after the shard; its presence marks the shard
  finished, so re-running skips it (resumable per shard; an interrupted shard is redone);
- ``index.json``: every shard's sidecar merged, written last (``ScenarioDataset`` reads it).

Every file is written atomically. An encoded scene is ``b"GRBS"``, a uint32 format version and a
uint32 header length, a JSON header (scenario id, extras, and name / dtype / shape / offset of
each array of ``Scenario.to_numpy()``), then the raw arrays, each 8-byte aligned. Decoding is a
memory copy plus ``np.frombuffer`` views, no protobuf and no pickle.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import struct
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from grbo.data.scenario import Scenario
from grbo.data.tfrecord import AtomicRecordWriter
from grbo.data.womd import expand_paths, read_scenarios
from grbo.errors import DataError
from grbo.fsutil import atomic_write_json

log = logging.getLogger(__name__)

FORMAT = "grbo-scene-cache"
VERSION = 1
_MAGIC = b"GRBS"
_HEAD = struct.Struct("<4sII")
_EXTRA_KEYS = ("source", "record", "offset", "timestamps", "tracks_to_predict_difficulty")


# ---- one scene <-> bytes ------------------------------------------------------------------
def encode_scene(scn: Scenario) -> bytes:
    """A B = 1 scene -> bytes (see the module docstring)."""
    arrays = scn.to_numpy()
    arrays.pop("scenario_id")
    specs, offset = [], 0
    for name, arr in arrays.items():
        arr = np.ascontiguousarray(arr)
        specs.append([name, arr.dtype.str, list(arr.shape), offset, arr.nbytes])
        offset += -(-arr.nbytes // 8) * 8
    extras = {k: scn.extras[k] for k in _EXTRA_KEYS if k in scn.extras}
    if "tracks_to_predict_difficulty" in extras:
        extras["tracks_to_predict_difficulty"] = {
            str(k): int(v) for k, v in extras["tracks_to_predict_difficulty"].items()
        }
    header = json.dumps({"scenario_id": scn.scenario_id[0], "arrays": specs, "extras": extras}).encode()
    header += b" " * (-(len(header) + _HEAD.size) % 8)
    body = bytearray(offset)
    for (_, _, _, off, nbytes), arr in zip(specs, arrays.values()):
        body[off : off + nbytes] = np.ascontiguousarray(arr).tobytes()
    return _HEAD.pack(_MAGIC, VERSION, len(header)) + header + bytes(body)


def decode_scene(data: bytes, *, where: str = "<bytes>") -> Scenario:
    """Inverse of ``encode_scene``; DataError (naming ``where``) on anything else."""
    if len(data) < _HEAD.size:
        raise DataError(f"{where}: not a grbo cache record (too short)")
    magic, version, hlen = _HEAD.unpack_from(data)
    if magic != _MAGIC or version != VERSION:
        raise DataError(f"{where}: not a grbo cache record (magic {magic!r}, version {version})")
    header = json.loads(bytes(data[_HEAD.size : _HEAD.size + hlen]))
    buf = bytearray(data[_HEAD.size + hlen :])  # writable, so torch.from_numpy shares it
    arrays = {"scenario_id": np.array([header["scenario_id"]])}
    for name, dtype, shape, off, nbytes in header["arrays"]:
        dt = np.dtype(dtype)
        arrays[name] = np.frombuffer(buf, dtype=dt, count=nbytes // dt.itemsize, offset=off).reshape(shape)
    scn = Scenario.from_numpy(arrays)
    extras = header.get("extras", {})
    if "tracks_to_predict_difficulty" in extras:
        extras["tracks_to_predict_difficulty"] = {
            int(k): v for k, v in extras["tracks_to_predict_difficulty"].items()
        }
    scn.extras.update(extras)
    return scn


# ---- prepare ----------------------------------------------------------------------------
def _output_names(files: list[Path]) -> list[str]:
    names = [f.name for f in files]
    if len(set(names)) == len(names):
        return [f"{n}.grbc" for n in names]
    return [f"{hashlib.sha1(str(f.resolve()).encode()).hexdigest()[:8]}-{f.name}.grbc" for f in files]


def _is_done(sidecar: Path, src: Path) -> bool:
    if not sidecar.exists() or not sidecar.with_suffix("").exists():
        return False
    try:
        meta = json.loads(sidecar.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    st = src.stat()
    return meta.get("source_size") == st.st_size and meta.get("source_mtime_ns") == st.st_mtime_ns


_COUNTER = None  # per-process shared scene counter (set by the pool initializer)


def _init_worker(counter) -> None:
    global _COUNTER
    _COUNTER = counter


def convert_shard(task: tuple[str, str, bool]) -> dict:
    """Convert one input TFRecord into one cache shard + sidecar; returns the sidecar dict."""
    src, dst, skip_bad = task
    stats: dict = {}
    ids: list[str] = []
    with AtomicRecordWriter(dst) as w:
        for scn in read_scenarios(src, skip_bad=skip_bad, stats=stats):
            w.write(encode_scene(scn))
            ids.append(scn.scenario_id[0])
            if _COUNTER is not None:
                with _COUNTER.get_lock():
                    _COUNTER.value += 1
    st = os.stat(src)
    meta = {
        "file": Path(dst).name,
        "source": str(src),
        "source_size": st.st_size,
        "source_mtime_ns": st.st_mtime_ns,
        "num_scenes": len(ids),
        "skipped": stats.get("skipped", 0),
        "bytes": os.path.getsize(dst),
        "offsets": w.offsets,
        "scenario_ids": ids,
    }
    atomic_write_json(f"{dst}.json", meta, indent=None)
    return meta


def prepare(
    inputs: str | os.PathLike | Iterable,
    out_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    skip_bad: bool = False,
    progress: bool = True,
) -> dict:
    """Convert Scenario TFRecords into the scene cache in ``out_dir`` (parallel, resumable).

    One worker process per input shard at a time; the progress bar counts shards and shows the
    scenes converted so far. Returns the index dict (also written to ``out_dir/index.json``):
    ``num_scenes``, ``skipped``, ``shards`` (the sidecars), ``converted`` (shards done in this
    run), ``reused`` (shards already finished by an earlier run).
    """
    files = expand_paths(inputs)
    out = Path(out_dir)
    shard_dir = out / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    dsts = [shard_dir / n for n in _output_names(files)]
    todo = [(str(f), str(d), skip_bad) for f, d in zip(files, dsts) if not _is_done(Path(f"{d}.json"), f)]
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    from tqdm import tqdm

    bar = tqdm(
        total=len(files),
        initial=len(files) - len(todo),
        unit="shard",
        desc="prepare",
        disable=not progress,
        dynamic_ncols=True,
    )
    ctx = mp.get_context("spawn")
    counter = ctx.Value("q", 0)
    try:
        if workers == 1:
            _init_worker(counter)
            for _meta in map(convert_shard, todo):
                bar.update(1)
                bar.set_postfix(scenes=counter.value)
        else:
            with ctx.Pool(workers, initializer=_init_worker, initargs=(counter,)) as pool:
                results = pool.imap_unordered(convert_shard, todo)
                done = 0
                while done < len(todo):
                    try:
                        results.next(timeout=0.5)
                        done += 1
                        bar.update(1)
                    except mp.TimeoutError:
                        pass
                    bar.set_postfix(scenes=counter.value)
    finally:
        _init_worker(None)
        bar.close()
    return write_index(out, dsts, converted=len(todo))


def write_index(out: Path, dsts: list[Path], converted: int = 0) -> dict:
    """Merge the sidecars of ``dsts`` into ``out/index.json``."""
    shards = [json.loads(Path(f"{d}.json").read_text()) for d in dsts]
    index = {
        "format": FORMAT,
        "version": VERSION,
        "num_scenes": sum(s["num_scenes"] for s in shards),
        "skipped": sum(s["skipped"] for s in shards),
        "num_shards": len(shards),
        "converted": converted,
        "reused": len(shards) - converted,
        "shards": shards,
    }
    atomic_write_json(out / "index.json", index, indent=None)
    return index


def load_index(cache_dir: str | os.PathLike) -> dict:
    """The ``index.json`` of a prepared cache; DataError if ``cache_dir`` is not one."""
    path = Path(cache_dir) / "index.json"
    try:
        index = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{cache_dir}: not a prepared grbo scene cache ({e})") from None
    if index.get("format") != FORMAT:
        raise DataError(f"{path}: format is {index.get('format')!r}, expected {FORMAT!r}")
    return index


def is_cache_dir(path: str | os.PathLike) -> bool:
    return os.path.isdir(path) and os.path.isfile(os.path.join(path, "index.json"))
