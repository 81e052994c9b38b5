"""The one scene datatype: ``Scenario``, a padded batch of B >= 1 scenes.

A single scene is a ``Scenario`` with B = 1; ``collate`` pads and stacks, ``scene(i)`` takes one
out again (trimmed of padding). Every tensor has the batch dimension first. Coordinates are the
WOMD scene frame (metres, as logged, cast to float32 without recentring, as the official WOSAC
code does). Time runs on the 10 Hz grid of ``NUM_STEPS = 91`` steps, current step index 10.

Shape letters: B scenes, A agents, T = 91 steps, P polylines, M map points (all polylines
concatenated), L signal-controlled lanes, E map links.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from grbo.constants import CURRENT_INDEX, NUM_STEPS


@dataclass(frozen=True)
class AgentTracks:
    """Agent states on the 10 Hz grid, scene frame. Padded agents and unseen steps have valid=False
    and zeros in every float field."""

    xyz: Tensor  # [B, A, T, 3] float32, box centre in metres
    heading: Tensor  # [B, A, T] float32, radians (as logged, not wrapped)
    velocity: Tensor  # [B, A, T, 2] float32, m/s, scene frame
    valid: Tensor  # [B, A, T] bool
    size: Tensor  # [B, A, 3] float32, length, width, height in metres (at the current step when valid
    #                there, as WOSAC uses; else the mean over valid steps)
    kind: Tensor  # [B, A] int64, AgentKind values
    object_id: Tensor  # [B, A] int64, WOMD track id
    is_sdc: Tensor  # [B, A] bool, the self-driving car (one per scene)
    to_predict: Tensor  # [B, A] bool, WOMD ``tracks_to_predict``
    of_interest: Tensor  # [B, A] bool, WOMD ``objects_of_interest``
    mask: Tensor  # [B, A] bool, True for real (not padded) agents

    @property
    def xy(self) -> Tensor:
        """[B, A, T, 2] float32."""
        return self.xyz[..., :2]

    @property
    def sim_mask(self) -> Tensor:
        """[B, A] bool: agents that must be simulated (WOSAC: valid at the current step)."""
        return self.mask & self.valid[:, :, CURRENT_INDEX]

    @property
    def eval_mask(self) -> Tensor:
        """[B, A] bool: agents WOSAC evaluates (the SDC plus tracks_to_predict, among sim agents)."""
        return self.sim_mask & (self.is_sdc | self.to_predict)


@dataclass(frozen=True)
class MapPolylines:
    """Map features as concatenated points plus per-polyline attributes (CSR layout).

    Polyline p of scene b owns points ``start[b, p] : start[b, p] + length[b, p]`` of ``points[b]``.
    Stop signs are one-point polylines; crosswalks, speed bumps and driveways are closed polygons.
    """

    points: Tensor  # [B, M, 3] float32, metres
    point_dir: Tensor  # [B, M, 2] float32, unit vector to the next point (last point: previous dir;
    #                    single-point polylines: zeros)
    point_polyline: Tensor  # [B, M] int64, owning polyline index, -1 for padding
    point_valid: Tensor  # [B, M] bool
    kind: Tensor  # [B, P] int64, MapKind
    type: Tensor  # [B, P] int64, the WOMD sub-type (LaneType / RoadLineType / RoadEdgeType), else 0
    feature_id: Tensor  # [B, P] int64, WOMD map feature id
    start: Tensor  # [B, P] int64, first point index
    length: Tensor  # [B, P] int64, number of points
    speed_limit: Tensor  # [B, P] float32, lanes' speed limit in m/s (0 where unknown)
    valid: Tensor  # [B, P] bool
    links: Tensor  # [B, E, 3] int64, (from polyline, to polyline, LinkKind)
    link_valid: Tensor  # [B, E] bool


@dataclass(frozen=True)
class TrafficSignals:
    """Traffic-signal states per controlled lane and step. Rows come from WOMD
    ``dynamic_map_states``; a step without an entry for the lane has valid=False."""

    lane: Tensor  # [B, L] int64, polyline index of the controlled lane (-1 for padding)
    lane_id: Tensor  # [B, L] int64, WOMD feature id of the lane
    state: Tensor  # [B, L, T] int64, SignalState (UNKNOWN where invalid)
    valid: Tensor  # [B, L, T] bool
    stop_point: Tensor  # [B, L, 3] float32, metres (zeros where unknown)
    mask: Tensor  # [B, L] bool, real (not padded) rows


@dataclass(frozen=True)
class Scenario:
    """A padded batch of B scenes (B = 1 for a single scene)."""

    scenario_id: tuple[str, ...]  # [B]
    agents: AgentTracks
    map: MapPolylines
    signals: TrafficSignals
    extras: dict[str, Any] = field(default_factory=dict, compare=False)  # free-form metadata

    # ---- basic properties -------------------------------------------------------------
    @property
    def num_scenes(self) -> int:
        return len(self.scenario_id)

    @property
    def device(self) -> torch.device:
        return self.agents.xyz.device

    @property
    def sdc_index(self) -> Tensor:
        """[B] int64, index of the SDC in the agent axis (-1 if none)."""
        has = self.agents.is_sdc.any(1)
        return torch.where(has, self.agents.is_sdc.float().argmax(1), torch.full_like(has, -1, dtype=torch.long))

    # ---- moving and checking ----------------------------------------------------------
    def to(self, device: torch.device | str) -> Scenario:
        return _map_tensors(self, lambda t: t.to(device, non_blocking=True))

    def validate(self) -> Scenario:
        """Check shapes and dtypes agree; raises ValueError naming the scene and field."""
        _validate(self)
        return self

    # ---- batching ---------------------------------------------------------------------
    def scene(self, i: int) -> Scenario:
        """Scene i as a B = 1 Scenario, trimmed of padding."""
        a = int(self.agents.mask[i].sum())
        p = int(self.map.valid[i].sum())
        m = int(self.map.point_valid[i].sum())
        e = int(self.map.link_valid[i].sum())
        s = int(self.signals.mask[i].sum())

        def take(t: Tensor, n: int | None) -> Tensor:
            t = t[i : i + 1]
            return t if n is None else t[:, :n]

        agents = AgentTracks(**{f.name: take(getattr(self.agents, f.name), a) for f in fields(AgentTracks)})
        sizes = {"P": p, "M": m, "E": e}
        mp = MapPolylines(**{f.name: take(getattr(self.map, f.name), sizes[_MAP_DIM[f.name]])
                             for f in fields(MapPolylines)})
        sig = TrafficSignals(**{f.name: take(getattr(self.signals, f.name), s) for f in fields(TrafficSignals)})
        return Scenario((self.scenario_id[i],), agents, mp, sig, dict(self.extras))

    def select(self, index: list[int] | Tensor) -> Scenario:
        """Sub-batch of the given scenes (kept padded to this batch's sizes)."""
        idx = torch.as_tensor(index, dtype=torch.long)
        out = _map_tensors(self, lambda t: t[idx.to(t.device)])
        return dataclasses.replace(out, scenario_id=tuple(self.scenario_id[int(j)] for j in idx))

    def repeat_interleave(self, g: int) -> Scenario:
        """Each scene g times in a row (rows b*g .. b*g+g-1 are scene b), e.g. for G rollouts."""
        out = _map_tensors(self, lambda t: t.repeat_interleave(g, dim=0))
        return dataclasses.replace(out, scenario_id=tuple(s for s in self.scenario_id for _ in range(g)))

    # ---- numpy round trip (cache files) -----------------------------------------------
    def to_numpy(self) -> dict[str, np.ndarray]:
        """Flat dict of arrays (``agents.xyz`` ...) plus ``scenario_id``; see ``from_numpy``."""
        out: dict[str, np.ndarray] = {"scenario_id": np.array(self.scenario_id)}
        for group in ("agents", "map", "signals"):
            obj = getattr(self, group)
            for f in fields(obj):
                out[f"{group}.{f.name}"] = getattr(obj, f.name).detach().cpu().numpy()
        return out

    @staticmethod
    def from_numpy(arrays: dict[str, np.ndarray]) -> Scenario:
        def group(cls: type, name: str) -> Any:
            return cls(**{f.name: torch.from_numpy(np.asarray(arrays[f"{name}.{f.name}"])) for f in fields(cls)})

        ids = tuple(str(s) for s in np.asarray(arrays["scenario_id"]).reshape(-1))
        return Scenario(ids, group(AgentTracks, "agents"), group(MapPolylines, "map"),
                        group(TrafficSignals, "signals"))


# Which padded dimension (after B) each map field has.
_MAP_DIM = {
    "points": "M", "point_dir": "M", "point_polyline": "M", "point_valid": "M",
    "kind": "P", "type": "P", "feature_id": "P", "start": "P", "length": "P", "speed_limit": "P",
    "valid": "P", "links": "E", "link_valid": "E",
}

# Padding value per field name (others pad with 0 / False).
_PAD = {"point_polyline": -1, "lane": -1, "object_id": -1, "feature_id": -1, "lane_id": -1}


def _map_tensors(scn: Scenario, fn: Any) -> Scenario:
    def g(obj: Any) -> Any:
        return dataclasses.replace(obj, **{f.name: fn(getattr(obj, f.name)) for f in fields(obj)})

    return dataclasses.replace(scn, agents=g(scn.agents), map=g(scn.map), signals=g(scn.signals))


def _pad_cat(tensors: list[Tensor], pad_value: float | int) -> Tensor:
    """Concatenate [1, n_i, ...] tensors along B, padding dim 1 to the max n_i."""
    n = max(t.shape[1] for t in tensors)
    out = []
    for t in tensors:
        if t.shape[1] < n:
            pad = torch.full((t.shape[0], n - t.shape[1], *t.shape[2:]), pad_value, dtype=t.dtype, device=t.device)
            t = torch.cat([t, pad], 1)
        out.append(t)
    return torch.cat(out, 0)


def collate(scenes: list[Scenario]) -> Scenario:
    """Pad and stack scenes (each may itself be a batch) into one Scenario."""
    if not scenes:
        raise ValueError("collate: empty list of scenes")

    def group(cls: type, name: str) -> Any:
        return cls(**{f.name: _pad_cat([getattr(getattr(s, name), f.name) for s in scenes], _PAD.get(f.name, 0))
                      for f in fields(cls)})

    ids = tuple(i for s in scenes for i in s.scenario_id)
    return Scenario(ids, group(AgentTracks, "agents"), group(MapPolylines, "map"), group(TrafficSignals, "signals"))


_EXPECTED: dict[str, tuple[tuple[str, ...], torch.dtype]] = {
    "agents.xyz": (("B", "A", "T", 3), torch.float32),
    "agents.heading": (("B", "A", "T"), torch.float32),
    "agents.velocity": (("B", "A", "T", 2), torch.float32),
    "agents.valid": (("B", "A", "T"), torch.bool),
    "agents.size": (("B", "A", 3), torch.float32),
    "agents.kind": (("B", "A"), torch.int64),
    "agents.object_id": (("B", "A"), torch.int64),
    "agents.is_sdc": (("B", "A"), torch.bool),
    "agents.to_predict": (("B", "A"), torch.bool),
    "agents.of_interest": (("B", "A"), torch.bool),
    "agents.mask": (("B", "A"), torch.bool),
    "map.points": (("B", "M", 3), torch.float32),
    "map.point_dir": (("B", "M", 2), torch.float32),
    "map.point_polyline": (("B", "M"), torch.int64),
    "map.point_valid": (("B", "M"), torch.bool),
    "map.kind": (("B", "P"), torch.int64),
    "map.type": (("B", "P"), torch.int64),
    "map.feature_id": (("B", "P"), torch.int64),
    "map.start": (("B", "P"), torch.int64),
    "map.length": (("B", "P"), torch.int64),
    "map.speed_limit": (("B", "P"), torch.float32),
    "map.valid": (("B", "P"), torch.bool),
    "map.links": (("B", "E", 3), torch.int64),
    "map.link_valid": (("B", "E"), torch.bool),
    "signals.lane": (("B", "L"), torch.int64),
    "signals.lane_id": (("B", "L"), torch.int64),
    "signals.state": (("B", "L", "T"), torch.int64),
    "signals.valid": (("B", "L", "T"), torch.bool),
    "signals.stop_point": (("B", "L", 3), torch.float32),
    "signals.mask": (("B", "L"), torch.bool),
}


def _validate(scn: Scenario) -> None:
    dims: dict[str, int] = {"B": len(scn.scenario_id), "T": NUM_STEPS}
    where = f"scenario {scn.scenario_id[0] if len(scn.scenario_id) == 1 else scn.scenario_id}"
    for key, (shape, dtype) in _EXPECTED.items():
        grp, name = key.split(".")
        t = getattr(getattr(scn, grp), name)
        if not isinstance(t, Tensor):
            raise ValueError(f"{where}: field {key} is {type(t).__name__}, expected a torch.Tensor")
        if t.dtype != dtype:
            raise ValueError(f"{where}: field {key} has dtype {t.dtype}, expected {dtype}")
        if t.dim() != len(shape):
            raise ValueError(f"{where}: field {key} has shape {tuple(t.shape)}, expected {shape}")
        for n, s in zip(t.shape, shape):
            if isinstance(s, int):
                if n != s:
                    raise ValueError(f"{where}: field {key} has shape {tuple(t.shape)}, expected {shape}")
            elif dims.setdefault(s, n) != n:
                raise ValueError(f"{where}: field {key} has {s}={n}, other fields have {s}={dims[s]}")
    a = scn.agents
    if not torch.isfinite(a.xyz[a.valid]).all() or not torch.isfinite(a.heading[a.valid]).all():
        raise ValueError(f"{where}: agents.xyz/heading hold NaN or inf at valid steps")
    if not torch.isfinite(scn.map.points[scn.map.point_valid]).all():
        raise ValueError(f"{where}: map.points hold NaN or inf")
