"""Log statistics used to validate the generator (tests, benchmark, docs/data.md).

All functions take a B = 1 ``Scenario`` and return plain numbers or numpy arrays.
"""

from __future__ import annotations

import numpy as np

from grbo.constants import AgentKind, MapKind
from grbo.data.scenario import Scenario


def _corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """xy [..., 2], heading/length/width [...] -> corners [..., 4, 2]."""
    c, s = np.cos(heading), np.sin(heading)
    u = np.stack([c, s], -1) * (length / 2)[..., None]
    v = np.stack([-s, c], -1) * (width / 2)[..., None]
    return np.stack([xy + u + v, xy + u - v, xy - u - v, xy - u + v], -2)


def overlap_pairs(scn: Scenario) -> np.ndarray:
    """Oriented-box overlap (separating axis test) of every agent pair at every step.

    -> [A, A, T] bool, False where either agent is invalid and on the diagonal.
    """
    a = scn.agents
    xy = a.xy[0].numpy().astype(np.float64)
    h = a.heading[0].numpy().astype(np.float64)
    valid = a.valid[0].numpy()
    size = a.size[0].numpy().astype(np.float64)
    n, t = valid.shape
    cor = _corners(
        xy, h, np.broadcast_to(size[:, None, 0], (n, t)), np.broadcast_to(size[:, None, 1], (n, t))
    )
    axes = np.stack(
        [np.stack([np.cos(h), np.sin(h)], -1), np.stack([-np.sin(h), np.cos(h)], -1)], -2
    )  # [A, T, 2, 2]
    # Project every box's corners on every box's two axes: [A(axis owner), A(box), T, 2, 4].
    proj = np.einsum("itkd,jtcd->ijtkc", axes, cor)
    lo, hi = proj.min(-1), proj.max(-1)
    own_lo = lo[np.arange(n), np.arange(n)]  # [A, T, 2]: box i on its own axes
    own_hi = hi[np.arange(n), np.arange(n)]
    # Separated along axis of i if box j's interval misses box i's interval.
    sep_i = (lo > own_hi[:, None]) | (hi < own_lo[:, None])  # [i, j, T, 2]
    separated = sep_i.any(-1) | sep_i.transpose(1, 0, 2, 3).any(-1)
    both = valid[:, None] & valid[None]
    out = ~separated & both
    out[np.arange(n), np.arange(n)] = False
    return out


def overlap_share(scn: Scenario) -> tuple[int, int]:
    """(agents overlapping another at some step, agents) over all logged agents."""
    ov = overlap_pairs(scn)
    return int(ov.any((1, 2)).sum()), int(scn.agents.mask[0].sum())


def near_moving_share(scn: Scenario, radius: float = 10.0, t: int = 10) -> float:
    """Share of agents valid at step t within ``radius`` m of another agent moving faster than 1 m/s."""
    a = scn.agents
    valid = a.valid[0, :, t].numpy()
    xy = a.xy[0, :, t].numpy()
    speed = np.linalg.norm(a.velocity[0, :, t].numpy(), axis=-1)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    other = valid[None] & (speed > 1.0)[None]
    np.fill_diagonal(other, False)
    near = ((d < radius) & other).any(1) & valid
    return float(near.sum() / max(valid.sum(), 1))


def vehicle_speeds(scn: Scenario) -> np.ndarray:
    """Speeds (m/s) of valid non-parked vehicles at all valid steps, flat."""
    a = scn.agents
    veh = (a.kind[0] == AgentKind.VEHICLE).numpy()
    sp = np.linalg.norm(a.velocity[0].numpy(), axis=-1)
    valid = a.valid[0].numpy() & veh[:, None]
    moved = (sp * valid).max(1) > 0.5
    return sp[valid & moved[:, None]]


def lane_link_gaps(scn: Scenario) -> np.ndarray:
    """Distance (m) from each SUCCESSOR link's source lane end to its target lane start."""
    from grbo.constants import LinkKind

    m = scn.map
    pts, start, length = m.points[0].numpy(), m.start[0].numpy(), m.length[0].numpy()
    links = m.links[0].numpy()
    succ = links[links[:, 2] == LinkKind.SUCCESSOR]
    assert (m.kind[0].numpy()[succ[:, :2]] == MapKind.LANE).all()
    end = pts[start[succ[:, 0]] + length[succ[:, 0]] - 1, :2]
    begin = pts[start[succ[:, 1]], :2]
    return np.linalg.norm(end - begin, axis=1)
