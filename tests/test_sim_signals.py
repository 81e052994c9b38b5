"""grbo.sim.signals on a hand-built intersection approach."""

from __future__ import annotations

import torch

from grbo.constants import SignalState
from grbo.sim.signals import build_traffic_light_map, nearest_lane_id, red_light_violations


def _map(state: int):
    # lane 7 runs along +x from x = 0 to 40 with its stop line at x = 20; lane 9 is parallel at y = 10
    lane7 = torch.stack([torch.linspace(0, 40, 41), torch.zeros(41)], -1)
    lane9 = torch.stack([torch.linspace(0, 40, 21), torch.full((21,), 10.0)], -1)
    states = torch.full((1, 6), state, dtype=torch.long)
    return build_traffic_light_map(
        [lane7, lane9],
        [7, 9],
        torch.tensor([7]),
        states,
        torch.ones(1, 6, dtype=torch.bool),
        torch.tensor([[20.0, 0.0, 0.0]]),
    )


def test_crossing_a_red_stop_line_is_a_violation_only_when_red():
    xy = torch.stack([torch.tensor([16.0, 18.0, 19.5, 20.5, 22.0, 24.0]), torch.full((6,), 0.3)], -1)[None]
    valid = torch.ones(1, 6, dtype=torch.bool)
    red = red_light_violations(xy, valid, _map(SignalState.STOP))
    assert red.tolist() == [[False, False, False, True, False, False]]
    assert not red_light_violations(xy, valid, _map(SignalState.GO)).any()
    assert not red_light_violations(xy, ~valid, _map(SignalState.ARROW_STOP)).any()


def test_other_lane_or_no_crossing_is_no_violation():
    tl = _map(SignalState.STOP)
    on_other = torch.stack([torch.linspace(16, 24, 6), torch.full((6,), 9.8)], -1)[None]
    stopped = torch.stack([torch.full((6,), 19.0), torch.zeros(6)], -1)[None]
    valid = torch.ones(1, 6, dtype=torch.bool)
    assert nearest_lane_id(on_other[0, :2], tl).tolist() == [9, 9]
    assert not red_light_violations(on_other, valid, tl).any()
    assert not red_light_violations(stopped, valid, tl).any()
