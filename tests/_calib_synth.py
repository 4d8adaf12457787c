"""Synthetic 2D scenes for the calibration tests: walls, pillars, walking people, ray casting.

Independent of peopleflow.sim on purpose: the algorithms are tested against geometry
built here, with exactly known poses and clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scene:
    segments: list[tuple[float, float, float, float]] = field(default_factory=list)
    circles: list[tuple[float, float, float]] = field(default_factory=list)  # static pillars


def room(w: float = 20.0, h: float = 12.0, pillars: bool = True) -> Scene:
    s = Scene()
    s.segments += [(0, 0, w, 0), (w, 0, w, h), (w, h, 0, h), (0, h, 0, 0)]
    # an alcove and a stub wall break the rectangle's symmetry
    s.segments += [(w * 0.6, h, w * 0.6, h - 2.0), (w * 0.6, h - 2.0, w * 0.75, h - 2.0)]
    s.segments += [(0, h * 0.3, 1.5, h * 0.3)]
    if pillars:
        s.circles += [(w * 0.3, h * 0.5, 0.25), (w * 0.7, h * 0.35, 0.3), (w * 0.5, h * 0.8, 0.2)]
    return s


def raycast(scene: Scene, pose: tuple[float, float, float], angles: np.ndarray,
            people: np.ndarray | None = None, person_r: float = 0.2, range_max: float = 30.0,
            noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Ranges (float32, NaN = no return) from a sensor at pose for beam angles (sensor frame)."""
    x0, y0, th = pose
    a = angles + th
    dx, dy = np.cos(a), np.sin(a)
    best = np.full(len(a), np.inf)
    for (x1, y1, x2, y2) in scene.segments:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x1 - x0) * ey - (y1 - y0) * ex) / den
            u = ((x1 - x0) * dy - (y1 - y0) * dx) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    circles = list(scene.circles)
    if people is not None:
        circles += [(float(p[0]), float(p[1]), person_r) for p in np.atleast_2d(people)]
    for (cx, cy, r) in circles:
        fx, fy = x0 - cx, y0 - cy
        b = fx * dx + fy * dy
        c = fx * fx + fy * fy - r * r
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        hit = (disc >= 0) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    out = best.astype(np.float64)
    if noise > 0:
        rng = rng or np.random.default_rng(0)
        out = out + rng.normal(0.0, noise, len(out))
    out[(out > range_max) | ~np.isfinite(out)] = np.nan
    return out.astype(np.float32)


@dataclass
class Walkers:
    """People walking straight lines across a room (bouncing at the walls) at ~1.3 m/s."""

    n: int
    w: float
    h: float
    seed: int = 0

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self.p0 = np.column_stack([rng.uniform(2, self.w - 2, self.n), rng.uniform(2, self.h - 2, self.n)])
        ang = rng.uniform(-math.pi, math.pi, self.n)
        sp = rng.uniform(0.9, 1.6, self.n)
        self.v = np.column_stack([np.cos(ang), np.sin(ang)]) * sp[:, None]

    def at(self, t: float) -> np.ndarray:
        lo = np.array([1.0, 1.0])
        hi = np.array([self.w - 1.0, self.h - 1.0])
        span = hi - lo
        p = self.p0 + self.v * t - lo
        # reflect at the walls: triangle wave
        p = np.abs(np.mod(p, 2 * span) - span)
        return hi - p


def sensor_angles(beams: int, angle_min_deg: float, inc_deg: float) -> np.ndarray:
    return np.deg2rad(angle_min_deg + inc_deg * np.arange(beams))
