"""WOMD ``Scenario`` TFRecords <-> ``Scenario`` datatype, without TensorFlow.

Reading parses each record with the raw-view schema of ``grbo.data.womd_proto`` and decodes the
object states and map points in bulk (``grbo.data.wire``); only per-track, per-feature and
per-signal work runs in Python. Conversion rules:

- agents in track order; ``kind = object_type - 1`` (UNSET -> OTHER); xyz is the float32 cast of
  the proto doubles (no recentring); invalid steps read as zeros;
- ``size`` is the box at the current step (index 10) if valid there, else the mean over valid
  steps (zeros for a track that is never valid);
- map polylines in feature order (stop signs as one-point polylines, polygons not closed by a
  repeated point), ``point_dir`` computed; links: lane exit lanes (SUCCESSOR), left / right
  neighbours, stop sign -> controlled lanes, ordered by kind, then source polyline;
- signals: one row per controlled lane in order of first appearance in ``dynamic_map_states``,
  with its state per step and its first ``stop_point`` (``lane`` is -1 for a lane id the map
  does not have; ``lane_id`` keeps the id);
- ``extras``: ``timestamps``, ``tracks_to_predict_difficulty`` ({track index: level}) and, from
  ``read_scenarios``, ``source`` / ``record`` / ``offset``.

Scenes shorter than 91 steps (the WOMD test split has 11) are padded with invalid steps.
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from google.protobuf.message import DecodeError

from grbo.constants import CURRENT_INDEX, NUM_STEPS, AgentKind, LinkKind, MapKind
from grbo.data import womd_proto as P
from grbo.data import womd_write
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals
from grbo.data.tfrecord import iter_records, write_records
from grbo.data.wire import decode_fixed
from grbo.errors import DataError

log = logging.getLogger(__name__)

MPH_TO_MPS = 0.44704
STATE_NAMES = (
    "center_x",
    "center_y",
    "center_z",
    "length",
    "width",
    "height",
    "heading",
    "velocity_x",
    "velocity_y",
    "valid",
)
_STATE_SPEC = {2 + i: (i, "d" if i < 3 else ("b" if i == 9 else "f")) for i in range(10)}
POINT_NAMES = ("x", "y", "z")
_POINT_SPEC = {1: (0, "d"), 2: (1, "d"), 3: (2, "d")}
_POLY_FIELD = {
    "lane": "polyline",
    "road_line": "polyline",
    "road_edge": "polyline",
    "crosswalk": "polygon",
    "speed_bump": "polygon",
    "driveway": "polygon",
}
_KIND = {
    "lane": MapKind.LANE,
    "road_line": MapKind.ROAD_LINE,
    "road_edge": MapKind.ROAD_EDGE,
    "crosswalk": MapKind.CROSSWALK,
    "speed_bump": MapKind.SPEED_BUMP,
    "driveway": MapKind.DRIVEWAY,
    "stop_sign": MapKind.STOP_SIGN,
}
TFRECORD_PATTERNS = ("*.tfrecord", "*.tfrecord-*", "*.tfrecords")


# ---- paths ------------------------------------------------------------------------------
def expand_paths(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """A file, a glob, a directory (its TFRecord files) or a list of those -> sorted file list.
    Raises DataError if nothing matches."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out: list[Path] = []
    for item in items:
        s = str(item)
        if os.path.isdir(s):
            found = sorted({f for pat in TFRECORD_PATTERNS for f in glob.glob(os.path.join(s, pat))})
            if not found:
                raise DataError(f"{s}: directory holds no TFRecord files ({', '.join(TFRECORD_PATTERNS)})")
            out += [Path(f) for f in found]
        elif os.path.isfile(s):
            out.append(Path(s))
        elif glob.has_magic(s):
            found = sorted(glob.glob(s))
            if not found:
                raise DataError(f"{s}: no file matches this pattern")
            out += [Path(f) for f in found if os.path.isfile(f)]
        else:
            raise DataError(f"{s}: no such file or directory")
    return out


# ---- reading ----------------------------------------------------------------------------
def read_scenarios(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    skip_bad: bool = False,
    check_crc: bool = True,
    stats: dict | None = None,
) -> Iterator[Scenario]:
    """Scenes (B = 1 each) of WOMD Scenario TFRecords in file order.

    paths: a file, glob, directory or list of those. A bad record (CRC mismatch, truncation, a
    payload that is not a Scenario, no valid agent, NaNs) raises ``DataError`` naming the file,
    record index and byte offset; with ``skip_bad`` it is logged and counted in
    ``stats["skipped"]`` instead (a truncated or mis-framed file is skipped from that point on).
    ``stats`` (optional dict) also receives ``"read"``.
    """
    stats = stats if stats is not None else {}
    stats.setdefault("read", 0)
    stats.setdefault("skipped", 0)
    for path in expand_paths(paths):
        records = iter_records(path, check_crc=check_crc)
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except DataError as e:
                if not skip_bad:
                    raise
                stats["skipped"] += 1
                log.warning("skipping the rest of %s: %s", path, e)
                break
            try:
                scn = scenario_from_bytes(
                    rec.data, where=f"{path}: record {rec.index} at byte offset {rec.offset}"
                )
            except DataError as e:
                if not skip_bad:
                    raise
                stats["skipped"] += 1
                log.warning("skipping: %s", e)
                continue
            scn.extras.update(source=str(path), record=rec.index, offset=rec.offset)
            stats["read"] += 1
            yield scn


def scenario_from_bytes(data: bytes, *, where: str = "<bytes>") -> Scenario:
    """Parse one serialized ``Scenario`` proto into a B = 1 ``Scenario``; DataError names ``where``."""
    try:
        raw = P.RawScenario.FromString(data)
    except (DecodeError, RuntimeError, ValueError) as e:
        raise DataError(f"{where}: payload is not a Scenario proto ({e})") from None
    if not raw.scenario_id and not raw.tracks:
        raise DataError(f"{where}: payload is not a Scenario proto (no scenario_id and no tracks)")
    try:
        return _convert(raw, where)
    except DecodeError as e:
        raise DataError(f"{where}: malformed Scenario proto ({e})") from None


def scenario_from_proto(msg) -> Scenario:
    """A parsed ``womd_proto.Scenario`` (or ``RawScenario``) message -> B = 1 ``Scenario``."""
    if isinstance(msg, P.RawScenario):
        return _convert(msg, f"scenario {msg.scenario_id}")
    return scenario_from_bytes(msg.SerializeToString(), where=f"scenario {msg.scenario_id}")


def _convert(raw, where: str) -> Scenario:
    if raw.HasField("current_time_index") and raw.current_time_index != CURRENT_INDEX:
        raise DataError(
            f"{where}: current_time_index is {raw.current_time_index}, grbo needs {CURRENT_INDEX}"
        )
    agents = _agents(raw, where)
    mp, id_to_index = _map(raw, where)
    signals = _signals(raw, id_to_index)
    extras = {
        "timestamps": list(raw.timestamps_seconds),
        "tracks_to_predict_difficulty": {r.track_index: r.difficulty for r in raw.tracks_to_predict},
    }
    scn = Scenario((raw.scenario_id,), agents, mp, signals, extras)
    try:
        return scn.validate()
    except ValueError as e:
        raise DataError(f"{where}: {e}") from None


def _agents(raw, where: str) -> AgentTracks:
    tracks = raw.tracks
    a = len(tracks)
    if a == 0:
        raise DataError(f"{where}: scenario {raw.scenario_id!r} has no tracks")
    state_lists = [t.states for t in tracks]
    steps = len(state_lists[0])
    if steps > NUM_STEPS or any(len(s) != steps for s in state_lists):
        counts = sorted({len(s) for s in state_lists})
        raise DataError(f"{where}: tracks have {counts} states, expected one count <= {NUM_STEPS}")
    items = [s for states in state_lists for s in states]
    st = np.zeros((a, NUM_STEPS, 10), dtype=np.float64)
    st[:, :steps] = decode_fixed(items, _STATE_SPEC, P.ObjectState, STATE_NAMES).reshape(a, steps, 10)
    valid = st[..., 9] != 0
    st[~valid] = 0.0
    if not valid.any():
        raise DataError(f"{where}: scenario {raw.scenario_id!r} has no valid agent state")
    if not np.isfinite(st[..., :9][valid]).all():
        bad = np.argwhere(~np.isfinite(st[..., :9]).all(-1) & valid)[0]
        raise DataError(f"{where}: track {bad[0]} (id {tracks[bad[0]].id}) has NaN/inf at step {bad[1]}")
    cur = valid[:, CURRENT_INDEX]
    n_valid = valid.sum(1, keepdims=True)
    mean_size = st[..., 3:6].sum(1) / np.maximum(n_valid, 1)
    size = np.where(cur[:, None], st[:, CURRENT_INDEX, 3:6], mean_size)
    obj_type = np.fromiter((t.object_type for t in tracks), dtype=np.int64, count=a)
    kind = np.where(obj_type == 0, int(AgentKind.OTHER), obj_type - 1)
    ids = np.fromiter((t.id for t in tracks), dtype=np.int64, count=a)
    is_sdc = np.zeros(a, dtype=bool)
    if raw.HasField("sdc_track_index") and 0 <= raw.sdc_track_index < a:
        is_sdc[raw.sdc_track_index] = True
    to_predict = np.zeros(a, dtype=bool)
    ttp = [r.track_index for r in raw.tracks_to_predict if 0 <= r.track_index < a]
    to_predict[ttp] = True
    of_interest = np.isin(ids, np.asarray(list(raw.objects_of_interest), dtype=np.int64))

    def t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x)).to(dtype).unsqueeze(0)

    return AgentTracks(
        xyz=t(st[..., 0:3].astype(np.float32), torch.float32),
        heading=t(st[..., 6].astype(np.float32), torch.float32),
        velocity=t(st[..., 7:9].astype(np.float32), torch.float32),
        valid=t(valid, torch.bool),
        size=t(size.astype(np.float32), torch.float32),
        kind=t(kind, torch.int64),
        object_id=t(ids, torch.int64),
        is_sdc=t(is_sdc, torch.bool),
        to_predict=t(to_predict, torch.bool),
        of_interest=t(of_interest, torch.bool),
        mask=torch.ones(1, a, dtype=torch.bool),
    )


def _map(raw, where: str) -> tuple[MapPolylines, dict[int, int]]:
    kinds, types, ids, lengths, speeds, point_items = [], [], [], [], [], []
    link_src: dict[int, list[tuple[int, int]]] = {k: [] for k in LinkKind}  # kind -> (from, to id)
    for feat in raw.map_features:
        which = feat.WhichOneof("feature_data")
        if which is None:
            continue  # a feature kind this schema does not know
        p = len(kinds)
        sub = getattr(feat, which)
        kinds.append(_KIND[which])
        ids.append(feat.id)
        speed, ftype = 0.0, 0
        if which == "stop_sign":
            point_items.append(sub.position.SerializeToString())
            lengths.append(1)
            link_src[LinkKind.STOP_SIGN_CONTROLS] += [(p, lane) for lane in sub.lane]
        else:
            pts = getattr(sub, _POLY_FIELD[which])
            point_items.extend(pts)
            lengths.append(len(pts))
            if which in ("lane", "road_line", "road_edge"):
                ftype = sub.type
            if which == "lane":
                speed = sub.speed_limit_mph * MPH_TO_MPS
                link_src[LinkKind.SUCCESSOR] += [(p, x) for x in sub.exit_lanes]
                link_src[LinkKind.LEFT_NEIGHBOR] += [(p, n.feature_id) for n in sub.left_neighbors]
                link_src[LinkKind.RIGHT_NEIGHBOR] += [(p, n.feature_id) for n in sub.right_neighbors]
        types.append(ftype)
        speeds.append(speed)
    pts = decode_fixed(point_items, _POINT_SPEC, P.MapPoint, POINT_NAMES)
    if not np.isfinite(pts).all():
        raise DataError(f"{where}: map points hold NaN/inf")
    id_to_index = {int(i): k for k, i in enumerate(ids)}
    links = [(s, id_to_index[d], int(k)) for k in LinkKind for s, d in link_src[k] if d in id_to_index]
    length = np.asarray(lengths, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64) if len(length) else length
    owner = np.repeat(np.arange(len(length), dtype=np.int64), length)
    points = pts.astype(np.float32)

    def t(x, dtype: torch.dtype) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype).unsqueeze(0)

    link_arr = np.asarray(links, dtype=np.int64).reshape(-1, 3)
    mp = MapPolylines(
        points=t(points, torch.float32).reshape(1, -1, 3),
        point_dir=t(point_directions(points, owner), torch.float32),
        point_polyline=t(owner, torch.int64),
        point_valid=torch.ones(1, len(owner), dtype=torch.bool),
        kind=t(np.asarray(kinds, dtype=np.int64), torch.int64),
        type=t(np.asarray(types, dtype=np.int64), torch.int64),
        feature_id=t(np.asarray(ids, dtype=np.int64), torch.int64),
        start=t(start, torch.int64),
        length=t(length, torch.int64),
        speed_limit=t(np.asarray(speeds, dtype=np.float32), torch.float32),
        valid=torch.ones(1, len(kinds), dtype=torch.bool),
        links=t(link_arr, torch.int64),
        link_valid=torch.ones(1, len(link_arr), dtype=torch.bool),
    )
    return mp, id_to_index


def point_directions(points: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Unit xy direction to the next point of the same polyline; the last point repeats the
    previous direction; single-point polylines and zero-length steps give zeros.
    points [M, 3] float32, owner [M] int64 -> [M, 2] float32."""
    m = len(points)
    out = np.zeros((m, 2), dtype=np.float32)
    if m < 2:
        return out
    d = (points[1:, :2] - points[:-1, :2]).astype(np.float32)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    unit = np.where(norm > 1e-6, d / np.maximum(norm, 1e-6), 0.0).astype(np.float32)
    same_next = owner[1:] == owner[:-1]  # point i has a next point in its polyline
    out[:-1][same_next] = unit[same_next]
    last = np.flatnonzero(~np.append(same_next, False))  # last point of each polyline
    has_prev = last[(last > 0)]
    has_prev = has_prev[owner[has_prev - 1] == owner[has_prev]]
    out[has_prev] = out[has_prev - 1]
    return out


def _signals(raw, id_to_index: dict[int, int]) -> TrafficSignals:
    row_of: dict[int, int] = {}
    rows, steps, states, stops = [], [], [], {}
    for step, dms in enumerate(raw.dynamic_map_states[:NUM_STEPS]):
        for ls in dms.lane_states:
            row = row_of.setdefault(ls.lane, len(row_of))
            rows.append(row)
            steps.append(step)
            states.append(ls.state)
            if row not in stops and ls.HasField("stop_point"):
                sp = ls.stop_point
                stops[row] = (sp.x, sp.y, sp.z)
    n = len(row_of)
    state = np.zeros((n, NUM_STEPS), dtype=np.int64)
    valid = np.zeros((n, NUM_STEPS), dtype=bool)
    state[rows, steps] = states
    valid[rows, steps] = True
    stop = np.zeros((n, 3), dtype=np.float64)
    for r, xyz in stops.items():
        stop[r] = xyz
    lane_ids = np.fromiter(row_of.keys(), dtype=np.int64, count=n)
    lane = np.asarray([id_to_index.get(int(i), -1) for i in lane_ids], dtype=np.int64)
    return TrafficSignals(
        lane=torch.from_numpy(lane).unsqueeze(0),
        lane_id=torch.from_numpy(lane_ids).unsqueeze(0),
        state=torch.from_numpy(state).unsqueeze(0),
        valid=torch.from_numpy(valid).unsqueeze(0),
        stop_point=torch.from_numpy(stop.astype(np.float32)).unsqueeze(0),
        mask=torch.ones(1, n, dtype=torch.bool),
    )


# ---- writing ----------------------------------------------------------------------------
def scenario_to_bytes(scn: Scenario, index: int = 0) -> bytes:
    """Serialized ``Scenario`` proto of scene ``index`` of a batch."""
    return womd_write.scene_to_raw(scn.scene(index)).SerializeToString()


def scenario_to_proto(scn: Scenario, index: int = 0):
    """Scene ``index`` of ``scn`` as a ``womd_proto.Scenario`` message."""
    return P.Scenario.FromString(scenario_to_bytes(scn, index))


def write_scenarios(path: str | os.PathLike, scenes: Iterable[Scenario]) -> int:
    """Write scenes (each a Scenario, batches are split) to one Scenario TFRecord file, atomically.
    Returns the number of records written."""

    def records() -> Iterator[bytes]:
        for scn in scenes:
            for i in range(scn.num_scenes):
                yield scenario_to_bytes(scn, i)

    return len(write_records(path, records()))
