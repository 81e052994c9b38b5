"""Scene selection for closed-loop planning: unprotected intersections where the SDC goes
straight or turns right (method.md, section 5).

Classification uses the SDC's logged future (indices 10..90) as its route:
- manoeuvre from the heading change over the route (unwrapped, radians; negative = right turn,
  since the scene frame is x-east / y-north, counter-clockwise positive);
- junction: the route passes a crossing lane (a lane centerline point within ``lane_radius``
  metres whose direction differs from the route's by more than ``cross_angle``), a fork or
  merge (two or more distinct lanes aligned with the route for at least ``fork_samples``
  consecutive route samples, or three at once), or a lane whose map links fork or merge
  (a successor link shared by two or more lanes);
- protection: a lane that the route follows (near and aligned) is controlled by a traffic signal
  with a known state at some step (or, for generated scenes, ``extras["control"] == "signal"``).
  Unprotected = at a junction and no signal on the route.
Scene lists are JSON: ``{"straight": [ids], "right_turn": [ids], "scenes": {id: info}}``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, LinkKind, MapKind, SignalState
from grbo.data.scenario import Scenario
from grbo.errors import DataError
from grbo.fsutil import atomic_write_json

SCENE_TYPES = ("straight", "right_turn", "left_turn", "other")


@dataclass(frozen=True)
class SceneClassConfig:
    """Thresholds of the classifier (degrees, metres)."""

    straight_max_deg: float = 20.0  # |heading change| below this: straight
    turn_min_deg: float = 45.0  # |heading change| in [turn_min, turn_max]: a turn
    turn_max_deg: float = 135.0
    min_route_m: float = 10.0  # shorter logged routes (waiting, parked) are "other"
    lane_radius: float = 1.5  # lane points this close to a route point count
    cross_angle_deg: float = 30.0  # lane direction vs route direction for a crossing lane
    sample_m: float = 1.0  # route resampling step
    fork_samples: int = 4  # consecutive samples with >= 2 aligned lanes that make a fork/merge


@dataclass(frozen=True)
class SceneInfo:
    """What the classifier found for one scene (angles in degrees, lengths in metres)."""

    scenario_id: str
    scene_type: str  # one of SCENE_TYPES
    heading_change_deg: float
    route_length_m: float
    at_junction: bool
    signalized: bool

    @property
    def unprotected(self) -> bool:
        return self.at_junction and not self.signalized


def ego_route(scn: Scenario, b: int = 0) -> tuple[Tensor, Tensor]:
    """The SDC's logged path from the current step on: xy [R, 2] and heading [R] at its valid
    steps in 10..90 (R may be 0). Raises DataError when the scene has no SDC."""
    e = int(scn.sdc_index[b])
    if e < 0:
        raise DataError(f"scenario {scn.scenario_id[b]}: no SDC (agents.is_sdc is all False)")
    valid = scn.agents.valid[b, e, CURRENT_INDEX:]
    return scn.agents.xy[b, e, CURRENT_INDEX:][valid], scn.agents.heading[b, e, CURRENT_INDEX:][valid]


def heading_change(heading: Tensor) -> float:
    """Total signed heading change of a path, unwrapping each step. heading [R] -> radians."""
    if heading.numel() < 2:
        return 0.0
    d = torch.diff(heading.double())
    d = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    return float(d.sum())


def resample_path(xy: Tensor, step: float) -> Tensor:
    """Points every ``step`` metres of arc length along a polyline xy [R, 2] -> [R', 2]."""
    if xy.shape[0] < 2:
        return xy
    seg = torch.linalg.norm(torch.diff(xy, dim=0), dim=-1)
    s = torch.cat([seg.new_zeros(1), torch.cumsum(seg, 0)])
    q = torch.arange(0.0, float(s[-1]) + 1e-6, step, dtype=xy.dtype, device=xy.device)
    i = torch.clamp(torch.searchsorted(s, q, right=True) - 1, 0, len(seg) - 1)
    frac = ((q - s[i]) / seg[i].clamp_min(1e-9)).clamp(0, 1)[:, None]
    return xy[i] + frac * (xy[i + 1] - xy[i])


def classify_scene(scn: Scenario, b: int = 0, cfg: SceneClassConfig = SceneClassConfig()) -> SceneInfo:
    """Classify scene b of a batch (see the module docstring)."""
    xy, heading = ego_route(scn, b)
    sid = scn.scenario_id[b]
    length = float(torch.linalg.norm(torch.diff(xy, dim=0), dim=-1).sum()) if len(xy) > 1 else 0.0
    dh = math.degrees(heading_change(heading))
    if length < cfg.min_route_m:
        kind = "other"
    elif abs(dh) <= cfg.straight_max_deg:
        kind = "straight"
    elif cfg.turn_min_deg <= abs(dh) <= cfg.turn_max_deg:
        kind = "right_turn" if dh < 0 else "left_turn"
    else:
        kind = "other"
    junction, signal = _junction_and_signal(scn, b, xy, cfg)
    return SceneInfo(sid, kind, round(dh, 3), round(length, 3), junction, signal)


def _junction_and_signal(scn: Scenario, b: int, xy: Tensor, cfg: SceneClassConfig) -> tuple[bool, bool]:
    pts = resample_path(xy.double(), cfg.sample_m)
    if len(pts) < 2:
        return False, False
    rdir = torch.diff(pts, dim=0)
    rdir = torch.cat([rdir, rdir[-1:]])
    rdir = rdir / torch.linalg.norm(rdir, dim=-1, keepdim=True).clamp_min(1e-9)
    mp = scn.map
    owner = mp.point_polyline[b]
    lane_pt = mp.point_valid[b] & (owner >= 0)
    lane_pt &= mp.kind[b][owner.clamp_min(0)] == int(MapKind.LANE)
    lxy, ldir, lown = mp.points[b, lane_pt, :2].double(), mp.point_dir[b, lane_pt].double(), owner[lane_pt]
    if len(lxy) == 0:
        return False, False
    near = torch.cdist(pts, lxy) <= cfg.lane_radius  # [R', L]
    cos = (rdir @ ldir.T).clamp(-1, 1)  # [R', L]
    limit = math.cos(math.radians(cfg.cross_angle_deg))
    cross, aligned = near & (cos < limit), near & (cos >= limit)
    route_lanes = torch.unique(lown[aligned.any(0)])
    junction = (bool(cross.any()) or _forks(aligned, lown, cfg.fork_samples)
                or _linked_fork(scn, b, route_lanes))
    sig = scn.signals
    known = (sig.valid[b] & (sig.state[b] != int(SignalState.UNKNOWN))).any(-1) & sig.mask[b]  # [L]
    signal_lanes = sig.lane[b][known]
    signalized = bool(torch.isin(route_lanes, signal_lanes).any()) if len(signal_lanes) else False
    # generated scenes name their junction control (grbo.data.synth); a signalized junction
    # controls every approach, including the SDC's
    signalized |= scn.extras.get("control") == "signal"
    return junction, signalized


def _forks(aligned: Tensor, owner: Tensor, run: int) -> bool:
    """Aligned lanes per route sample: >= 3 somewhere, or >= 2 for ``run`` consecutive samples."""
    num_lanes = int(owner.max()) + 1
    hit = torch.zeros(aligned.shape[0], num_lanes, dtype=torch.bool, device=aligned.device)
    rows, cols = aligned.nonzero(as_tuple=True)
    hit[rows, owner[cols]] = True
    count = hit.sum(-1)  # [R']
    if bool((count >= 3).any()):
        return True
    two = (count >= 2).long()
    if len(two) < run:
        return False
    return bool((torch.nn.functional.conv1d(two[None, None].float(), torch.ones(1, 1, run)) >= run).any())


def _linked_fork(scn: Scenario, b: int, lanes: Tensor) -> bool:
    """A route lane with two or more successors or predecessors in the map links."""
    links, ok = scn.map.links[b], scn.map.link_valid[b] & (scn.map.links[b, :, 2] == int(LinkKind.SUCCESSOR))
    if not bool(ok.any()) or len(lanes) == 0:
        return False
    src, dst = links[ok, 0], links[ok, 1]
    n = int(max(int(src.max()), int(dst.max()), int(lanes.max()))) + 1
    succ = torch.bincount(src, minlength=n)
    pred = torch.bincount(dst, minlength=n)
    return bool(((succ[lanes] >= 2) | (pred[lanes] >= 2)).any())


def select_scenes(scenes: Iterable[Scenario], *, types: tuple[str, ...] = ("straight", "right_turn"),
                  unprotected_only: bool = True, cfg: SceneClassConfig = SceneClassConfig(),
                  max_per_type: int | None = None) -> dict:
    """Classify every scene (each B >= 1) and collect the ids of the wanted types.

    Returns ``{type: [scenario ids], ..., "scenes": {id: SceneInfo as dict}}``.
    """
    out: dict = {t: [] for t in types}
    infos: dict[str, dict] = {}
    for batch in scenes:
        for b in range(batch.num_scenes):
            info = classify_scene(batch, b, cfg)
            infos[info.scenario_id] = {**asdict(info), "unprotected": info.unprotected}
            if info.scene_type not in out or (unprotected_only and not info.unprotected):
                continue
            if max_per_type is None or len(out[info.scene_type]) < max_per_type:
                out[info.scene_type].append(info.scenario_id)
    out["scenes"] = infos
    return out


def save_scene_list(path: str | Path, selection: dict, **meta: object) -> Path:
    """Write a selection from ``select_scenes`` (plus free-form metadata) as JSON, atomically."""
    return atomic_write_json(path, {**selection, "meta": dict(meta)})


def load_scene_list(path: str | Path) -> dict[str, list[str]]:
    """Read a scene list: ``{type: [ids]}``. A plain JSON list of ids is read as ``{"all": ids}``."""
    try:
        obj = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not a JSON scene list ({e})") from e
    if isinstance(obj, list):
        return {"all": [str(s) for s in obj]}
    if not isinstance(obj, dict):
        raise DataError(f"{path}: expected a JSON object of scene-type -> ids, got {type(obj).__name__}")
    out = {k: [str(s) for s in v] for k, v in obj.items() if isinstance(v, list)}
    if not out:
        raise DataError(f"{path}: no list of scenario ids in it (keys: {sorted(obj)})")
    return out
