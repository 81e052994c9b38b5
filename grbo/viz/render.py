"""Bird's-eye rendering of a scene (log or rollout) with matplotlib (Agg).

``SceneView`` draws the static map once into an Axes and then updates only the agent artists per
frame, so animations stay fast. ``render_frame`` is the one-call API for a still image.

Trajectories: by default the logged tracks are drawn. A rollout can be drawn instead by passing
``traj`` as [A, 91, 3] (x, y, heading for every step, scene frame) or [A, 80, 3] (steps 11..90,
as ``Rollout.traj`` has; the history comes from the log). With ``traj`` given, agents valid at the
current step (the simulated agents) are shown at every future step. Coordinates on the axes are
metres relative to the view centre (the SDC at the current step unless ``centre`` is given).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402

from grbo.constants import CURRENT_INDEX, DT, NUM_STEPS, AgentKind, MapKind, RoadLineType, SignalState  # noqa: E402
from grbo.data.scenario import Scenario  # noqa: E402

BACKGROUND = "#d4d4d4"
KIND_COLOR = {
    AgentKind.VEHICLE: "#3a6fb0",
    AgentKind.PEDESTRIAN: "#f28e2b",
    AgentKind.CYCLIST: "#2e9e4f",
    AgentKind.OTHER: "#8c6bb1",
}
SDC_COLOR = "#d62728"
SIGNAL_COLOR = {
    SignalState.UNKNOWN: "#7f7f7f",
    SignalState.ARROW_STOP: "#e31a1c",
    SignalState.STOP: "#e31a1c",
    SignalState.FLASHING_STOP: "#fb9a99",
    SignalState.ARROW_CAUTION: "#ffd92f",
    SignalState.CAUTION: "#ffd92f",
    SignalState.FLASHING_CAUTION: "#ffed6f",
    SignalState.ARROW_GO: "#1fbf3f",
    SignalState.GO: "#1fbf3f",
}
_YELLOW = {
    RoadLineType.BROKEN_SINGLE_YELLOW,
    RoadLineType.BROKEN_DOUBLE_YELLOW,
    RoadLineType.SOLID_SINGLE_YELLOW,
    RoadLineType.SOLID_DOUBLE_YELLOW,
    RoadLineType.PASSING_DOUBLE_YELLOW,
}
_BROKEN = {
    RoadLineType.BROKEN_SINGLE_WHITE,
    RoadLineType.BROKEN_SINGLE_YELLOW,
    RoadLineType.BROKEN_DOUBLE_YELLOW,
}
_DOUBLE = {
    RoadLineType.SOLID_DOUBLE_WHITE,
    RoadLineType.BROKEN_DOUBLE_YELLOW,
    RoadLineType.SOLID_DOUBLE_YELLOW,
    RoadLineType.PASSING_DOUBLE_YELLOW,
}


def _np(x: torch.Tensor | np.ndarray) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def agent_states(
    scn: Scenario, traj: torch.Tensor | np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy [A, 91, 2], heading [A, 91], valid [A, 91]) of scene 0: the log, or ``traj`` spliced in."""
    a = scn.agents
    xy, head, valid = _np(a.xy[0]).astype(np.float64), _np(a.heading[0]).astype(np.float64), _np(a.valid[0])
    if traj is None:
        return xy, head, valid
    tr = _np(traj).astype(np.float64)
    n = xy.shape[0]
    if tr.ndim != 3 or tr.shape[0] != n or tr.shape[2] != 3 or tr.shape[1] not in (NUM_STEPS, NUM_STEPS - 11):
        raise ValueError(f"traj has shape {tr.shape}; expected [A={n}, 91 or 80, 3] (x, y, heading)")
    first = NUM_STEPS - tr.shape[1]
    sim = valid[:, CURRENT_INDEX]
    xy, head, valid = xy.copy(), head.copy(), valid.copy()
    xy[:, first:] = np.where(sim[:, None, None], tr[..., :2], xy[:, first:])
    head[:, first:] = np.where(sim[:, None], tr[..., 2], head[:, first:])
    future = np.zeros_like(valid)
    future[:, CURRENT_INDEX + 1 :] = True
    valid = np.where(future, sim[:, None], valid)
    return xy, head, valid


def _corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    u = np.stack([c, s], -1) * (length / 2)[..., None]
    v = np.stack([-s, c], -1) * (width / 2)[..., None]
    return np.stack([xy + u + v, xy + u - v, xy - u - v, xy - u + v], -2)


def _polylines(scn: Scenario) -> list[tuple[int, int, np.ndarray]]:
    m = scn.map
    pts = _np(m.points[0, :, :2]).astype(np.float64)
    out = []
    for p in np.flatnonzero(_np(m.valid[0])):
        s, n = int(m.start[0, p]), int(m.length[0, p])
        out.append((int(m.kind[0, p]), int(m.type[0, p]), pts[s : s + n]))
    return out


class SceneView:
    """A scene drawn into one Axes; ``update(t)`` moves the agents to step t (0..90)."""

    def __init__(
        self,
        ax: Axes,
        scn: Scenario,
        traj: torch.Tensor | np.ndarray | None = None,
        *,
        radius: float = 60.0,
        centre: np.ndarray | None = None,
        title: str | None = None,
        trail: int = 10,
        legend: bool = True,
    ) -> None:
        if scn.num_scenes != 1:
            raise ValueError(f"SceneView draws one scene; got a batch of {scn.num_scenes} (use scn.scene(i))")
        self.ax, self.scn, self.trail = ax, scn, trail
        self.xy, self.heading, self.valid = agent_states(scn, traj)
        a = scn.agents
        self.size = _np(a.size[0]).astype(np.float64)
        self.kind = _np(a.kind[0])
        self.is_sdc, self.pred = _np(a.is_sdc[0]), _np(a.to_predict[0])
        if centre is None:
            sdc = int(scn.sdc_index[0])
            centre = (
                self.xy[sdc, CURRENT_INDEX]
                if sdc >= 0 and self.valid[sdc, CURRENT_INDEX]
                else self.xy[self.valid].mean(0)
                if self.valid.any()
                else np.zeros(2)
            )
        self.centre = np.asarray(centre, dtype=np.float64)
        ax.set_facecolor(BACKGROUND)
        ax.set_xlim(-radius, radius)
        ax.set_ylim(-radius, radius)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x (m, from SDC)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
        if title:
            ax.set_title(title, fontsize=9)
        self._draw_map()
        self._scale_bar(radius)
        fill = np.array([KIND_COLOR.get(int(k), "#8c6bb1") for k in self.kind], dtype=object)
        fill[self.is_sdc] = SDC_COLOR
        self.fill = list(fill)
        self.edge = ["black" if (s or p) else "#202020" for s, p in zip(self.is_sdc, self.pred)]
        self.lw = [1.6 if (s or p) else 0.5 for s, p in zip(self.is_sdc, self.pred)]
        self.boxes = PolyCollection([], zorder=6)
        self.noses = LineCollection([], colors="white", linewidths=0.8, zorder=7)
        self.trails = LineCollection([], linewidths=1.2, alpha=0.55, zorder=5)
        ax.add_collection(self.trails)
        ax.add_collection(self.boxes)
        ax.add_collection(self.noses)
        self.pred_marks = ax.scatter(
            [], [], s=22, marker="*", c="#ffe000", edgecolors="black", linewidths=0.4, zorder=8
        )
        self.clock = ax.text(
            0.02,
            0.97,
            "",
            transform=ax.transAxes,
            fontsize=8,
            va="top",
            bbox=dict(facecolor="white", alpha=0.7, lw=0),
        )
        if legend:
            self._legend()
        self.dynamic = [self.boxes, self.noses, self.trails, self.pred_marks, self.clock]
        if self.signals is not None:
            self.dynamic.append(self.signals)

    # ---- static layer -------------------------------------------------------------------
    def _draw_map(self) -> None:
        ax, c = self.ax, self.centre
        lanes, edges, stops, lines = [], [], [], {}
        for kind, typ, pts in _polylines(self.scn):
            p = pts - c
            if kind == MapKind.LANE:
                lanes.append(p)
            elif kind == MapKind.ROAD_EDGE:
                edges.append(p)
            elif kind == MapKind.ROAD_LINE:
                lines.setdefault(typ, []).append(p)
            elif kind in (MapKind.CROSSWALK, MapKind.SPEED_BUMP, MapKind.DRIVEWAY) and len(p) >= 3:
                style = {
                    MapKind.CROSSWALK: ("white", "////"),
                    MapKind.SPEED_BUMP: ("#c49c00", "xx"),
                    MapKind.DRIVEWAY: ("#9e9e9e", ".."),
                }[kind]
                ax.add_patch(
                    Polygon(
                        p, closed=True, facecolor="none", edgecolor=style[0], hatch=style[1], lw=0.6, zorder=2
                    )
                )
            elif kind == MapKind.STOP_SIGN:
                stops.append(p[0])
        ax.add_collection(LineCollection(lanes, colors="#9a9a9a", linewidths=0.5, zorder=1))
        for typ, segs in lines.items():
            color = "#f0b400" if typ in _YELLOW else "white"
            ls = (0, (4, 4)) if typ in _BROKEN else "solid"
            lw = 1.4 if typ in _DOUBLE else 0.9
            ax.add_collection(LineCollection(segs, colors=color, linewidths=lw, linestyles=ls, zorder=3))
        ax.add_collection(LineCollection(edges, colors="black", linewidths=1.2, zorder=3))
        if stops:
            s = np.array(stops)
            ax.scatter(
                s[:, 0], s[:, 1], marker="8", s=40, c="#c00000", edgecolors="white", linewidths=0.8, zorder=4
            )
        sig = self.scn.signals
        rows = np.flatnonzero(_np(sig.mask[0]))
        self.sig_state, self.sig_valid = _np(sig.state[0])[rows], _np(sig.valid[0])[rows]
        pts = _np(sig.stop_point[0, :, :2])[rows].astype(np.float64) - c
        self.signals = (
            ax.scatter(pts[:, 0], pts[:, 1], s=28, marker="s", edgecolors="black", linewidths=0.5, zorder=4)
            if len(rows)
            else None
        )

    def _scale_bar(self, radius: float) -> None:
        length = 10.0 if radius <= 80 else 50.0
        x0, y0 = -radius * 0.92, -radius * 0.92
        self.ax.plot([x0, x0 + length], [y0, y0], color="black", lw=2.5, zorder=9, solid_capstyle="butt")
        self.ax.text(
            x0 + length / 2,
            y0 + radius * 0.025,
            f"{length:.0f} m",
            ha="center",
            va="bottom",
            fontsize=7,
            zorder=9,
        )

    def _legend(self) -> None:
        handles = [
            Patch(facecolor=KIND_COLOR[k], edgecolor="#202020", label=k.name.lower())
            for k in (AgentKind.VEHICLE, AgentKind.PEDESTRIAN, AgentKind.CYCLIST)
        ]
        handles += [
            Patch(facecolor=SDC_COLOR, edgecolor="black", label="SDC"),
            Line2D(
                [],
                [],
                marker="*",
                color="none",
                markerfacecolor="#ffe000",
                markeredgecolor="black",
                label="to predict",
            ),
        ]
        self.ax.legend(handles=handles, loc="upper right", fontsize=6, framealpha=0.8)

    # ---- dynamic layer ------------------------------------------------------------------
    def update(self, t: int) -> list:
        """Move agents, trails and signal colours to step t; returns the changed artists."""
        t = int(np.clip(t, 0, NUM_STEPS - 1))
        vis = np.flatnonzero(self.valid[:, t])
        xy = self.xy[vis, t] - self.centre
        h = self.heading[vis, t]
        corners = _corners(xy, h, self.size[vis, 0], self.size[vis, 1])
        self.boxes.set_verts(list(corners))
        self.boxes.set_facecolor([self.fill[i] for i in vis])
        self.boxes.set_edgecolor([self.edge[i] for i in vis])
        self.boxes.set_linewidth([self.lw[i] for i in vis])
        front = xy + np.stack([np.cos(h), np.sin(h)], -1) * (self.size[vis, 0:1] / 2)
        mid = xy + np.stack([np.cos(h), np.sin(h)], -1) * (self.size[vis, 0:1] / 6)
        self.noses.set_segments(list(np.stack([mid, front], 1)))
        # Trails: the contiguous valid run ending at t (never bridging a gap), at most `trail` steps.
        lo = max(0, t - self.trail)
        win = self.valid[vis, lo : t + 1]  # [n, L]
        steps = np.arange(win.shape[1])
        first = np.where(~win, steps, -1).max(1) + 1  # [n] first step of the run ending at t
        take = np.maximum(steps[None], first[:, None])
        trail = np.take_along_axis(self.xy[vis, lo : t + 1], take[..., None], 1) - self.centre
        self.trails.set_segments(list(trail))
        self.trails.set_color([self.fill[i] for i in vis])
        marks = vis[self.pred[vis]]
        self.pred_marks.set_offsets(self.xy[marks, t] - self.centre if len(marks) else np.zeros((0, 2)))
        self.clock.set_text(f"t = {(t - CURRENT_INDEX) * DT:+.1f} s  (step {t})")
        artists = [self.boxes, self.noses, self.trails, self.pred_marks, self.clock]
        if self.signals is not None:
            state = np.where(self.sig_valid[:, t], self.sig_state[:, t], SignalState.UNKNOWN)
            self.signals.set_facecolor([SIGNAL_COLOR.get(SignalState(int(s)), "#7f7f7f") for s in state])
            artists.append(self.signals)
        return artists


def render_frame(
    scn: Scenario,
    t: int = CURRENT_INDEX,
    traj: torch.Tensor | np.ndarray | None = None,
    ax: Axes | None = None,
    **kw,
) -> Axes:
    """Draw scene 0 of ``scn`` at step t into ``ax`` (a new 7x7 inch figure if None); returns the Axes.
    Keyword arguments go to ``SceneView`` (radius, centre, title, trail, legend)."""
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 7), dpi=110)
    kw.setdefault("title", f"scenario {scn.scenario_id[0]}")
    view = SceneView(ax, scn, traj, **kw)
    view.update(t)
    return ax


def save_png(
    scn: Scenario, out: str, t: int = CURRENT_INDEX, traj: torch.Tensor | np.ndarray | None = None, **kw
) -> None:
    """Render one frame to a PNG file (written atomically)."""
    import io

    from grbo.fsutil import atomic_write_bytes

    ax = render_frame(scn, t, traj, **kw)
    buf = io.BytesIO()
    ax.figure.savefig(buf, format="png", bbox_inches="tight")
    plt.close(ax.figure)
    atomic_write_bytes(out, buf.getvalue())


__all__ = ["SceneView", "render_frame", "save_png", "agent_states", "KIND_COLOR", "SDC_COLOR", "SIGNAL_COLOR"]
