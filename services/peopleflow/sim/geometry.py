"""Vectorised 2D ray casting against line segments and circles.

Every function takes all rays of a scan at once (one origin, an array of world-frame
directions) and all shapes at once, and returns, per ray, the distance to the first hit
(`inf` where nothing is hit). Shapes:

- segments: float array (M, 4) of `x1, y1, x2, y2`;
- circles: centres (K, 2) and radii (K,).

Public functions:

- `ray_segments(ox, oy, angles, segments) -> (dist, index, cos_incidence)`
- `ray_circles(ox, oy, angles, centres, radii) -> (dist, index)`
- `box_segments(x0, y0, x1, y1) -> (4, 4)` an axis-aligned rectangle as four segments
- `polygon_segments(points, closed=True) -> (M, 4)`
- `transform_points(points, x, y, yaw)` rigid transform of (N, 2) points
- `point_in_polygon(px, py, polygon) -> bool array`
- `nearest_on_segments(points, segments) -> (N, M, 2)` nearest points, for avoidance forces
- `crosses_segments(p, q, segments) -> (N,) bool` whether the path p[i] -> q[i] crosses a segment

Pure numpy; no state.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def ray_segments(
    ox: float, oy: float, angles: np.ndarray, segments: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of each ray from (ox, oy) along world angle `angles` with `segments`.

    Returns (dist, index, cos_incidence): distance (inf = no hit), the hit segment's
    index (-1 = none) and |cos| of the angle between ray and the segment's normal
    (1 = head-on, 0 = grazing), which the sensor model uses for grazing dropouts.
    """
    angles = np.asarray(angles, dtype=np.float64)
    n = angles.shape[0]
    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    if segments.shape[0] == 0:
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n)
    dx = np.cos(angles)[:, None]
    dy = np.sin(angles)[:, None]
    px = segments[None, :, 0] - ox
    py = segments[None, :, 1] - oy
    ex = (segments[:, 2] - segments[:, 0])[None, :]
    ey = (segments[:, 3] - segments[:, 1])[None, :]
    # Solve o + t d = p + u e:  t = (p x e) / (d x e),  u = (p x d) / (d x e)
    denom = dx * ey - dy * ex
    parallel = np.abs(denom) < _EPS
    safe = np.where(parallel, 1.0, denom)
    t = (px * ey - py * ex) / safe
    u = (px * dy - py * dx) / safe
    hit = (~parallel) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
    t = np.where(hit, t, np.inf)
    idx = np.argmin(t, axis=1)
    dist = t[np.arange(n), idx]
    none = ~np.isfinite(dist)
    idx = np.where(none, -1, idx)
    # |cos incidence| = |d . normal| = |d x e| / |e|
    seg_len = np.hypot(ex[0], ey[0])
    cos_inc = np.abs(denom[np.arange(n), np.maximum(idx, 0)]) / np.maximum(seg_len[np.maximum(idx, 0)], _EPS)
    cos_inc = np.where(none, 0.0, cos_inc)
    return dist, idx, cos_inc


def ray_circles(
    ox: float, oy: float, angles: np.ndarray, centres: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray with a set of circles: (dist (inf = none), index (-1 = none)).

    A ray starting inside a circle does not hit it (a sensor is not inside a leg)."""
    angles = np.asarray(angles, dtype=np.float64)
    n = angles.shape[0]
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (centres.shape[0],))
    if centres.shape[0] == 0:
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    qx = centres[None, :, 0] - ox
    qy = centres[None, :, 1] - oy
    b = qx * np.cos(angles)[:, None] + qy * np.sin(angles)[:, None]
    c = (qx * qx + qy * qy - radii[None, :] ** 2)
    disc = b * b - c
    ok = (disc >= 0.0) & (b > 0.0) & (c > 0.0)
    t = np.where(ok, b - np.sqrt(np.where(ok, disc, 0.0)), np.inf)
    idx = np.argmin(t, axis=1)
    dist = t[np.arange(n), idx]
    idx = np.where(np.isfinite(dist), idx, -1)
    return dist, idx


def box_segments(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """An axis-aligned rectangle as four segments (closed outline)."""
    return polygon_segments([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def polygon_segments(points, closed: bool = True) -> np.ndarray:
    """A polyline (or closed polygon) as (M, 4) segments."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    q = np.roll(p, -1, axis=0) if closed else p[1:]
    p = p if closed else p[:-1]
    return np.hstack([p, q])


def transform_points(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Apply the rigid transform (x, y, yaw) to (N, 2) points: R(yaw) p + (x, y)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y])


def transform_segments(segments: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    s = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    a = transform_points(s[:, :2], x, y, yaw)
    b = transform_points(s[:, 2:], x, y, yaw)
    return np.hstack([a, b])


def point_in_polygon(px, py, polygon) -> np.ndarray:
    """Even-odd rule test of points (arrays px, py) against a polygon [(x, y), ...]."""
    px = np.atleast_1d(np.asarray(px, dtype=np.float64))
    py = np.atleast_1d(np.asarray(py, dtype=np.float64))
    poly = np.asarray(polygon, dtype=np.float64)
    inside = np.zeros(px.shape, dtype=bool)
    x1, y1 = poly[:, 0], poly[:, 1]
    x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
    for a, b, c, d in zip(x1, y1, x2, y2, strict=True):
        crosses = ((b > py) != (d > py)) & (px < (c - a) * (py - b) / ((d - b) + _EPS * (d == b)) + a)
        inside ^= crosses
    return inside


def nearest_on_segments(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Nearest point of every segment to every point: (N, M, 2)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    a = s[None, :, :2]
    e = (s[:, 2:] - s[:, :2])[None, :, :]
    ee = np.maximum(np.sum(e * e, axis=2), _EPS)
    u = np.clip(np.sum((p[:, None, :] - a) * e, axis=2) / ee, 0.0, 1.0)
    return a + u[..., None] * e


def crosses_segments(p: np.ndarray, q: np.ndarray, segments: np.ndarray, pairwise: bool = False) -> np.ndarray:
    """Whether each straight path p[i] -> q[i] crosses any of the segments (touching an end
    point counts). `pairwise`: segments[i] is the only segment tested for path i."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    if not len(s) or not len(p):
        return np.zeros(len(p), dtype=bool)
    d = (q - p)[:, None, :]
    if pairwise:
        a = s[:, None, :2]
        e = (s[:, 2:] - s[:, :2])[:, None, :]
    else:
        a = s[None, :, :2]
        e = (s[:, 2:] - s[:, :2])[None, :, :]
    w = a - p[:, None, :]
    den = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    ok = np.abs(den) > _EPS
    safe = np.where(ok, den, 1.0)
    t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / safe
    u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / safe
    return np.any(ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1), axis=1)
