"""Hand-made scenes for the token tests (built in code, no files)."""

from __future__ import annotations

import torch

from grbo.constants import NUM_STEPS
from grbo.data.scenario import AgentTracks, MapPolylines, Scenario, TrafficSignals


def make_scenario(xy: torch.Tensor, heading: torch.Tensor, valid: torch.Tensor | None = None,
                  kind: torch.Tensor | None = None, velocity: torch.Tensor | None = None,
                  map_points: list[torch.Tensor] | None = None, map_kind: list[int] | None = None,
                  map_type: list[int] | None = None) -> Scenario:
    """One scene (B = 1) from agent tracks xy [A, 91, 2], heading [A, 91] and optional polylines."""
    a = xy.shape[0]
    valid = torch.ones(a, NUM_STEPS, dtype=torch.bool) if valid is None else valid
    kind = torch.zeros(a, dtype=torch.long) if kind is None else kind
    if velocity is None:
        velocity = torch.zeros(a, NUM_STEPS, 2)
        velocity[:, 1:] = (xy[:, 1:] - xy[:, :-1]) / 0.1
        velocity[:, 0] = velocity[:, 1]
    xyz = torch.cat([xy, torch.zeros(a, NUM_STEPS, 1)], -1) * valid[..., None]
    agents = AgentTracks(
        xyz=xyz[None].float(), heading=(heading * valid)[None].float(),
        velocity=(velocity * valid[..., None])[None].float(),
        valid=valid[None], size=torch.tensor([[4.5, 2.0, 1.6]]).repeat(a, 1)[None], kind=kind[None],
        object_id=torch.arange(a)[None], is_sdc=(torch.arange(a) == 0)[None],
        to_predict=torch.zeros(1, a, dtype=torch.bool),
        of_interest=torch.zeros(1, a, dtype=torch.bool), mask=torch.ones(1, a, dtype=torch.bool))
    map_points = map_points or []
    p = len(map_points)
    pts = torch.cat([m.float() for m in map_points]) if p else torch.zeros(0, 2)
    pts3 = torch.cat([pts, torch.zeros(len(pts), 1)], -1)
    lengths = torch.tensor([len(m) for m in map_points], dtype=torch.long)
    starts = torch.cumsum(lengths, 0) - lengths
    d = torch.zeros_like(pts)
    if len(pts) > 1:
        d[:-1] = torch.nn.functional.normalize(pts[1:] - pts[:-1], dim=-1)
    mp = MapPolylines(
        points=pts3[None], point_dir=d[None],
        point_polyline=torch.repeat_interleave(torch.arange(p), lengths)[None],
        point_valid=torch.ones(1, len(pts), dtype=torch.bool),
        kind=torch.tensor(map_kind or [0] * p, dtype=torch.long)[None],
        type=torch.tensor(map_type or [0] * p, dtype=torch.long)[None],
        feature_id=torch.arange(p)[None], start=starts[None], length=lengths[None],
        speed_limit=torch.zeros(1, p), valid=torch.ones(1, p, dtype=torch.bool),
        links=torch.zeros(1, 0, 3, dtype=torch.long), link_valid=torch.zeros(1, 0, dtype=torch.bool))
    sig = TrafficSignals(
        lane=torch.zeros(1, 0, dtype=torch.long), lane_id=torch.zeros(1, 0, dtype=torch.long),
        state=torch.zeros(1, 0, NUM_STEPS, dtype=torch.long),
        valid=torch.zeros(1, 0, NUM_STEPS, dtype=torch.bool),
        stop_point=torch.zeros(1, 0, 3), mask=torch.zeros(1, 0, dtype=torch.bool))
    return Scenario(("handmade",), agents, mp, sig).validate()


def random_tracks(num: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth random vehicle-like tracks: xy [num, 91, 2], heading [num, 91]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(91) * 0.1
    v0 = torch.rand(num, 1, generator=g) * 20
    acc = (torch.rand(num, 1, generator=g) - 0.5) * 3
    yaw = (torch.rand(num, 1, generator=g) - 0.5) * 0.4
    h0 = (torch.rand(num, 1, generator=g) - 0.5) * 6
    speed = (v0 + acc * t).clamp(min=0)
    heading = h0 + yaw * t
    step = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * speed[..., None] * 0.1
    xy = torch.cumsum(step, 1) + torch.rand(num, 1, 2, generator=g) * 100
    return xy, heading
