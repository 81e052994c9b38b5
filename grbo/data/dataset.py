"""Random access and streaming over many WOMD shards or a prepared cache, torch DataLoader ready.

- ``ScenarioDataset(paths)``: map-style dataset over Scenario TFRecords (a byte-offset index
  built by reading only the record headers, optionally saved to / loaded from ``index_file``) or
  over a prepared cache directory (``grbo.data.cache``; its ``index.json`` has the offsets).
  Items are B = 1 ``Scenario`` s; ``loader()`` builds a ``DataLoader`` that collates them.
- ``ScenarioStream(paths)``: iterable dataset reading shards sequentially (the fastest way
  through a dataset), shards split across DataLoader workers, shard order and a shuffle buffer
  seeded per epoch.

Both hold no open file across pickling, so worker processes (fork or spawn) open their own.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from grbo.data import cache
from grbo.data.scenario import Scenario, collate
from grbo.data.tfrecord import index_records, iter_records, read_record
from grbo.data.womd import expand_paths, read_scenarios, scenario_from_bytes
from grbo.errors import DataError
from grbo.fsutil import atomic_write_json

MAX_OPEN_FILES = 32  # per process, for random access over many shards
PathsLike = str | os.PathLike | Iterable[str | os.PathLike]


def _single_dir(paths: PathsLike) -> Path | None:
    if isinstance(paths, (str, os.PathLike)) and cache.is_cache_dir(paths):
        return Path(paths)
    return None


class ScenarioDataset(Dataset):
    """Map-style dataset of B = 1 scenes over TFRecord shards or a prepared cache.

    paths: file, glob, directory, list of those, or a cache directory. index_file: optional JSON
    path where the TFRecord byte-offset index is stored and reused (keyed by file size / mtime).
    """

    def __init__(
        self, paths: PathsLike, *, index_file: str | os.PathLike | None = None, check_crc: bool = True
    ):
        self.check_crc = check_crc
        cache_dir = _single_dir(paths)
        self.is_cache = cache_dir is not None
        if cache_dir is not None:
            index = cache.load_index(cache_dir)
            self.files = [cache_dir / "shards" / s["file"] for s in index["shards"]]
            per_file = [np.asarray(s["offsets"], dtype=np.int64) for s in index["shards"]]
            self._ids = [i for s in index["shards"] for i in s["scenario_ids"]]
        else:
            self.files = expand_paths(paths)
            per_file = _tfrecord_index(self.files, index_file, check_crc)
            self._ids = None
        self.file_index = np.concatenate(
            [np.full(len(o), k, dtype=np.int32) for k, o in enumerate(per_file)] or [np.zeros(0, np.int32)]
        )
        self.record_index = np.concatenate([np.arange(len(o)) for o in per_file] or [np.zeros(0, np.int64)])
        self.offsets = np.concatenate(per_file or [np.zeros(0, np.int64)])
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.offsets)

    def record_sizes(self) -> np.ndarray:
        """[N] bytes of each scene's record (framing included), from the index: a size proxy."""
        # a record ends where the next one of its file starts, the file's last one at the file's end
        ends = np.array([os.path.getsize(f) for f in self.files], dtype=np.int64)[self.file_index]
        same_file = self.file_index[1:] == self.file_index[:-1]
        ends[:-1][same_file] = self.offsets[1:][same_file]
        return ends - self.offsets

    @property
    def scenario_ids(self) -> list[str] | None:
        """Scenario ids in dataset order (known without parsing only for a cache)."""
        return self._ids

    def _handle(self, k: int):
        if self._pid != os.getpid():  # forked worker: never share the parent's file objects
            self._handles, self._pid = {}, os.getpid()
        f = self._handles.pop(k, None)
        if f is None:
            if len(self._handles) >= MAX_OPEN_FILES:  # close the least recently used shard
                self._handles.pop(next(iter(self._handles))).close()
            f = open(self.files[k], "rb")  # noqa: SIM115
        self._handles[k] = f  # re-insert: dict order is recency order
        return f

    def __getitem__(self, i: int) -> Scenario:
        if not -len(self) <= i < len(self):
            raise IndexError(f"scene index {i} out of range for {len(self)} scenes")
        i = int(i) % len(self)
        k, off, rec = int(self.file_index[i]), int(self.offsets[i]), int(self.record_index[i])
        path = self.files[k]
        data = read_record(path, off, index=rec, check_crc=self.check_crc, f=self._handle(k))
        where = f"{path}: record {rec} at byte offset {off}"
        scn = (
            cache.decode_scene(data, where=where) if self.is_cache else scenario_from_bytes(data, where=where)
        )
        scn.extras.update(source=str(path), record=rec, offset=off)
        return scn

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"] = {}
        return state

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}

    def permutation(self, seed: int, epoch: int = 0) -> np.ndarray:
        """A seeded shuffle of the scene indices [N] (same for the same seed and epoch)."""
        return np.random.default_rng([seed, epoch]).permutation(len(self))

    def loader(
        self,
        batch_size: int = 1,
        *,
        shuffle: bool = False,
        num_workers: int = 0,
        seed: int = 0,
        drop_last: bool = False,
        **kwargs,
    ) -> DataLoader:
        """A DataLoader yielding collated ``Scenario`` batches."""
        gen = torch.Generator().manual_seed(seed)
        return DataLoader(
            self,
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=num_workers,
            generator=gen,
            drop_last=drop_last,
            collate_fn=collate,
            persistent_workers=num_workers > 0,
            **kwargs,
        )


def _tfrecord_index(
    files: list[Path], index_file: str | os.PathLike | None, check_crc: bool
) -> list[np.ndarray]:
    saved: dict = {}
    if index_file and os.path.exists(index_file):
        try:
            saved = json.loads(Path(index_file).read_text())
        except json.JSONDecodeError:
            saved = {}
    out, changed = [], False
    for f in files:
        st = f.stat()
        entry = saved.get(str(f))
        if entry and entry["size"] == st.st_size and entry["mtime_ns"] == st.st_mtime_ns:
            out.append(np.asarray(entry["offsets"], dtype=np.int64))
            continue
        offsets = index_records(f, check_crc=check_crc)
        saved[str(f)] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "offsets": offsets.tolist()}
        out.append(offsets)
        changed = True
    if index_file and changed:
        atomic_write_json(index_file, saved, indent=None)
    return out


class ScenarioStream(IterableDataset):
    """Sequential reading of many shards; each DataLoader worker takes every n-th shard.

    shuffle: shard order and a ``buffer``-scene shuffle buffer, seeded by (seed, epoch); call
    ``set_epoch`` between epochs. Cache directories and TFRecords both work.
    """

    def __init__(
        self,
        paths: PathsLike,
        *,
        shuffle: bool = False,
        seed: int = 0,
        buffer: int = 64,
        skip_bad: bool = False,
        check_crc: bool = True,
    ):
        cache_dir = _single_dir(paths)
        self.cache_dir = cache_dir
        if cache_dir is not None:
            self.files = [cache_dir / "shards" / s["file"] for s in cache.load_index(cache_dir)["shards"]]
        else:
            self.files = expand_paths(paths)
        self.shuffle, self.seed, self.buffer, self.epoch = shuffle, seed, buffer, 0
        self.skip_bad, self.check_crc = skip_bad, check_crc

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _scenes(self, files: list[Path]) -> Iterator[Scenario]:
        if self.cache_dir is None:
            yield from read_scenarios(files, skip_bad=self.skip_bad, check_crc=self.check_crc)
            return
        for f in files:
            for rec in iter_records(f, check_crc=self.check_crc):
                scn = cache.decode_scene(
                    rec.data, where=f"{f}: record {rec.index} at byte offset {rec.offset}"
                )
                yield scn

    def __iter__(self) -> Iterator[Scenario]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.files)) if self.shuffle else np.arange(len(self.files))
        mine = [self.files[int(i)] for i in order[wid::nw]]
        if not self.shuffle:
            yield from self._scenes(mine)
            return
        rng = np.random.default_rng([self.seed, self.epoch, wid])
        buf: list[Scenario] = []
        for scn in self._scenes(mine):
            if len(buf) < self.buffer:
                buf.append(scn)
                continue
            j = int(rng.integers(len(buf)))
            buf[j], scn = scn, buf[j]
            yield scn
        rng.shuffle(buf)
        yield from buf


def load_scenarios(paths: PathsLike, *, skip_bad: bool = False, limit: int | None = None) -> list[Scenario]:
    """All scenes (B = 1 each) of TFRecords or a prepared cache, in file order (first ``limit``)."""
    if _single_dir(paths) is not None:
        ds = ScenarioDataset(paths)
        n = len(ds) if limit is None else min(limit, len(ds))
        try:
            return [ds[i] for i in range(n)]
        finally:
            ds.close()
    out = []
    for scn in read_scenarios(paths, skip_bad=skip_bad):
        if limit is not None and len(out) >= limit:
            break
        out.append(scn)
    if not out:
        raise DataError(f"{paths}: no scenes read")
    return out
