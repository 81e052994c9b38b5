"""Map segmentation into 5 m segments (reference 1.2, 1.3)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from _tokens_helpers import make_scenario

from grbo.constants import LaneType, MapKind, RoadEdgeType, RoadLineType
from grbo.tokens.map_tokens import polygons_to_polylines, segment_map

WOMD = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"


def _scene(polylines, kinds, types=None):
    return make_scenario(torch.zeros(1, 91, 2), torch.zeros(1, 91), map_points=polylines, map_kind=kinds,
                         map_type=types)


def test_straight_23m_polyline_gives_five_segments_5m_apart():
    line = torch.stack([torch.arange(24.0), torch.zeros(24)], -1)  # 0 .. 23 m, 1 m apart
    m = segment_map(_scene([line], [MapKind.LANE], [LaneType.SURFACE_STREET]))
    # the last vertex is dropped (22 m left): 4 full segments + a 2 m tail of 5 resampled points
    assert m.valid.sum() == 5
    assert torch.allclose(m.xy[0, :, 0], torch.tensor([0.0, 5.0, 10.0, 15.0, 20.0]))
    assert torch.allclose(m.heading[0], torch.zeros(5))
    expected = torch.stack([torch.arange(11) * 0.5, torch.zeros(11)], -1)
    assert torch.allclose(m.shape[0, 0], expected, atol=1e-6)
    tail = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0])  # padded with the last point
    assert torch.allclose(m.shape[0, 4, :, 0], tail, atol=1e-6)
    assert m.point_type[0].tolist() == [1] * 5 and m.polygon_class[0].tolist() == [0] * 5


def test_gap_split_short_features_and_rotation():
    h = 0.7
    d = torch.tensor([math.cos(h), math.sin(h)])
    first = torch.arange(0.0, 6.5, 0.5)[:, None] * d
    pts = torch.cat([first, (torch.arange(0.0, 8.0, 2.0)[:, None] + 10.0) * d])
    short = torch.tensor([[50.0, 50.0], [51.0, 50.0], [52.0, 50.0]])  # 3 points -> 2 after the drop: skipped
    stop = torch.tensor([[60.0, 60.0]])
    m = segment_map(_scene([pts, short, stop], [MapKind.ROAD_EDGE, MapKind.LANE, MapKind.STOP_SIGN],
                           [RoadEdgeType.BOUNDARY, 0, 0]))
    # piece 1: 0 .. 6 m -> segment at 0 + tail 5 .. 6 m; 4 m gap; piece 2: 10 .. 14 m (last vertex 16 dropped)
    starts = (m.xy[0] @ d).tolist()
    assert [round(s, 4) for s in starts] == [0.0, 5.0, 10.0]
    assert torch.allclose(m.heading[0], torch.full((3,), h), atol=1e-5)
    assert torch.allclose(m.shape[0, 2, -1], torch.tensor([4.0, 0.0]), atol=1e-5)  # the 10 .. 14 m piece
    assert m.point_type[0].tolist() == [4, 4, 4] and m.polygon_class[0].tolist() == [1, 1, 1]


def test_crosswalk_becomes_two_edges_both_ways():
    cw = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 10.0], [0.0, 10.0]])
    line, row = polygons_to_polylines(cw.double(), torch.tensor([0]), torch.tensor([4]))
    assert line.shape == (44, 2) and (row == 0).all()  # 2 long edges x 11 points x forward and back
    ends = torch.tensor([[4.0, 0], [4, 10], [4, 10], [4, 0], [0, 10], [0, 0], [0, 0], [0, 10]])
    assert torch.allclose(line[[0, 10, 11, 21, 22, 32, 33, 43]].float(), ends)
    m = segment_map(_scene([cw], [MapKind.CROSSWALK]))
    assert m.point_type[0].unique().tolist() == [9] and m.polygon_class[0].unique().tolist() == [3]
    headings = torch.round(m.heading[0] / (math.pi / 2)).long().tolist()
    assert set(headings) == {1, -1}  # both directions along the long edges


def test_road_line_classes():
    line = torch.stack([torch.arange(8.0), torch.zeros(8)], -1)
    types = [RoadLineType.BROKEN_SINGLE_WHITE, RoadLineType.SOLID_SINGLE_YELLOW,
             RoadLineType.SOLID_DOUBLE_YELLOW]
    m = segment_map(_scene([line, line + 20, line + 40], [MapKind.ROAD_LINE] * 3, types))
    assert m.point_type[0, m.valid[0]].tolist() == [6, 6, 7, 7, 8, 8]


def _real_scenes():
    if not WOMD.is_dir():
        pytest.skip(f"{WOMD} not present")
    from grbo.data.womd import read_scenarios

    return list(read_scenarios(sorted(WOMD.glob("*.tfrecord"))))


def test_real_scenes_segment_consistently():
    # speed is measured by benchmarks/bench_tokens.py, not asserted here (machines differ)
    scenes = _real_scenes()
    lights = torch.zeros(5, dtype=torch.long)
    for scn in scenes:
        m = segment_map(scn)
        v = m.valid[0]
        assert v.sum() > 100
        steps = (m.shape[0, v, 1:] - m.shape[0, v, :-1]).norm(dim=-1)
        assert steps.max() <= 0.5 + 1e-4  # resampled every 0.5 m (tails repeat their last point)
        assert torch.allclose(m.shape[0, v, 0], torch.zeros(1, 2), atol=1e-4)
        assert m.shape[0, v, 1, 1].abs().max() < 1e-3  # first interval along +x
        assert m.point_type[0, v].max() <= 9 and m.polygon_class[0, v].max() <= 3
        lights += torch.bincount(m.light[0, v], minlength=5)
    assert lights[1:].sum() > 0  # some scenes have signals at index 10
