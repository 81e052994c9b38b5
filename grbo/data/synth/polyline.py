"""Small numpy helpers for 2-D polylines used by the road builder (metres, local junction frame)."""

from __future__ import annotations

import numpy as np


def arc_length(pts: np.ndarray) -> np.ndarray:
    """Cumulative arc length. pts [N, 2] -> [N] metres, starting at 0."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline at (about) uniform spacing ``step``; keeps both end points. [N, 2] -> [K, 2]."""
    s = arc_length(pts)
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], 1)


def tangents(pts: np.ndarray) -> np.ndarray:
    """Unit tangent per point (forward difference, last point repeats). [N, 2] -> [N, 2]."""
    d = np.diff(pts, axis=0)
    d = np.concatenate([d, d[-1:]], 0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def offset(pts: np.ndarray, dist: float) -> np.ndarray:
    """Shift a polyline sideways by ``dist`` metres (positive = left of travel). [N, 2] -> [N, 2]."""
    t = tangents(pts)
    # Central tangents give a cleaner offset on curves than forward differences.
    if len(pts) > 2:
        c = pts[2:] - pts[:-2]
        t[1:-1] = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-t[:, 1], t[:, 0]], 1)
    return pts + dist * normal


def bezier(
    p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, step: float = 0.5, tension: float = 0.38
) -> np.ndarray:
    """Cubic Bezier from p0 leaving with heading h0 to p3 arriving with heading h3 (radians).

    Control arms are ``tension`` times the chord, which for a 90 degree turn is close to a circular
    arc. Returns points resampled at ``step`` metres, [K, 2].
    """
    chord = float(np.linalg.norm(p3 - p0))
    c = tension * chord
    p1 = p0 + c * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - c * np.array([np.cos(h3), np.sin(h3)])
    u = np.linspace(0.0, 1.0, max(int(chord / step) * 3, 8))[:, None]
    raw = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3
    return resample(raw, step)


def arm_reference(
    start: np.ndarray, heading: float, length: float, curve_at: float, curvature: float, step: float = 1.0
) -> np.ndarray:
    """A road arm's reference line: straight for ``curve_at`` metres, then a constant-curvature arc.

    start [2], heading radians, curvature 1/m (positive bends left). Returns [K, 2] at ``step``.
    """
    s = np.arange(0.0, length + 1e-6, step)
    bend = np.clip(s - curve_at, 0.0, None)
    psi = heading + curvature * bend
    dx, dy = np.cos(psi) * step, np.sin(psi) * step
    xy = np.stack([np.cumsum(dx) - dx[0], np.cumsum(dy) - dy[0]], 1)
    return start + xy


def closed_box(centre: np.ndarray, heading: float, half_len: float, half_wid: float) -> np.ndarray:
    """A closed rectangle polygon (5 points, first repeated) around centre, axis along heading."""
    c, s = np.cos(heading), np.sin(heading)
    u, v = np.array([c, s]), np.array([-s, c])
    corners = [
        centre + u * half_len + v * half_wid,
        centre - u * half_len + v * half_wid,
        centre - u * half_len - v * half_wid,
        centre + u * half_len - v * half_wid,
    ]
    return np.array(corners + corners[:1])
