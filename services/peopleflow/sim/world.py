"""The static map of a simulated site: walls and obstacles as segments and circles.

`World(segments, circles, radii, walkable, labels)`:

- `segments` (M, 4) float: walls and obstacle outlines, `x1, y1, x2, y2` in the site frame;
- `circles` (K, 2) and `radii` (K,): round pillars;
- `walkable`: list of axis-aligned rectangles `(x0, y0, x1, y1)` where via points and stop
  spots of simulated people may be drawn (the open floor of the hall); keep sensor yaws of the
  reference at multiples of 90 degrees so they stay rectangles in the site frame;
- `floor`: polygons `[(x, y), ...]` where people can be at all (hall, hallways, rooms); used
  to check that nobody walks through a wall (empty = not described);
- `labels`: free-form names of the parts (for plots and docs), index-aligned with nothing.

`World.transformed(x, y, yaw)` returns the same world moved by a rigid transform; the
presets draw a hall in a convenient drawing frame and then move it so the reference sensor
sits at the origin of the site frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import point_in_polygon, transform_points, transform_segments


@dataclass
class World:
    segments: np.ndarray
    circles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    walkable: list[tuple[float, float, float, float]] = field(default_factory=list)
    floor: list[list[tuple[float, float]]] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.segments = np.asarray(self.segments, dtype=np.float64).reshape(-1, 4)
        self.circles = np.asarray(self.circles, dtype=np.float64).reshape(-1, 2)
        self.radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        if self.radii.shape[0] != self.circles.shape[0]:
            raise ValueError("world: one radius per circle")

    def transformed(self, x: float, y: float, yaw: float) -> World:
        """The world moved by R(yaw) p + (x, y). Walkable rectangles become their bounding boxes,
        so only use yaw multiples of 90 degrees when walkable areas matter."""
        walk = []
        for x0, y0, x1, y1 in self.walkable:
            c = transform_points([(x0, y0), (x1, y1)], x, y, yaw)
            walk.append((float(c[:, 0].min()), float(c[:, 1].min()), float(c[:, 0].max()), float(c[:, 1].max())))
        return World(
            segments=transform_segments(self.segments, x, y, yaw),
            circles=transform_points(self.circles, x, y, yaw) if len(self.circles) else self.circles.copy(),
            radii=self.radii.copy(),
            walkable=walk,
            floor=[[tuple(map(float, q)) for q in transform_points(poly, x, y, yaw)] for poly in self.floor],
            labels=list(self.labels),
        )

    def on_floor(self, px, py) -> np.ndarray:
        """Whether points lie on the floor (inside any floor polygon)."""
        px = np.atleast_1d(np.asarray(px, dtype=np.float64))
        py = np.atleast_1d(np.asarray(py, dtype=np.float64))
        inside = np.zeros(px.shape, dtype=bool)
        for poly in self.floor:
            inside |= point_in_polygon(px, py, poly)
        return inside

    def obstacle_segments(self) -> np.ndarray:
        """Segments plus each pillar approximated by a square, for people's avoidance forces."""
        if not len(self.circles):
            return self.segments
        extra = []
        for (cx, cy), r in zip(self.circles, self.radii, strict=True):
            extra.append([cx - r, cy - r, cx + r, cy - r])
            extra.append([cx + r, cy - r, cx + r, cy + r])
            extra.append([cx + r, cy + r, cx - r, cy + r])
            extra.append([cx - r, cy + r, cx - r, cy - r])
        return np.vstack([self.segments, np.asarray(extra)])
