"""Events from tracks (pure), as the contract fixes them:

- `enter` once per track whose FIRST detection lies in a portal (t: that detection),
- `exit` once per track whose LAST detection lies in a portal (t: that detection), when
  the track ends (deleted by the tracker, or the input ends),
- `walk` / `stop` each time a track's motion state changes; its first state counts as a
  change (t: the frame where the state is first reported),
- `angle` is the heading measured from the site frame's +x axis.

`EventDetector.frame(t_ns, tracks, ended)` takes what the tracker reports each frame
(anything with the TrackOut fields: id, x, y, heading, state, first_ns/x/y,
last_ns/x/y; `ended` may also hold ids of tracks reported before) and returns the
events of that frame in time order.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class EventParams:
    portal_margin_m: float = 0.0  # grow portals by this (detections at the edge of view)


@dataclass
class Event:
    t_ns: int
    track_id: int
    event: str  # enter | exit | walk | stop
    x: float
    y: float
    angle: float
    portal: str = ""
    frame: int = 0


def point_in_polygon(x: np.ndarray | float, y: np.ndarray | float, poly: Sequence[tuple[float, float]]) -> np.ndarray:
    """Even-odd rule, vectorised over points."""
    px = np.atleast_1d(np.asarray(x, dtype=np.float64))
    py = np.atleast_1d(np.asarray(y, dtype=np.float64))
    inside = np.zeros(px.shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        crosses = (y1 > py) != (y2 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = x1 + (py - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (px < xint)
    return inside


def _inside(x: float, y: float, poly: Sequence[tuple[float, float]]) -> bool:
    """point_in_polygon for one point, in plain Python (numpy per edge costs more than the test)."""
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def _dist_to_polygon(x: float, y: float, poly: Sequence[tuple[float, float]]) -> float:
    best = np.inf
    n = len(poly)
    for i in range(n):
        ax, ay = poly[i]
        bx, by = poly[(i + 1) % n]
        dx, dy = bx - ax, by - ay
        L = dx * dx + dy * dy
        u = 0.0 if L == 0 else min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / L))
        best = min(best, float(np.hypot(x - (ax + u * dx), y - (ay + u * dy))))
    return best


class EventDetector:
    def __init__(self, portals: Iterable[Any] = (), params: EventParams | None = None):
        """portals: objects with `name` and `polygon` (config.Portal) or (name, polygon) pairs."""
        self.portals: list[tuple[str, tuple[tuple[float, float], ...]]] = []
        for prt in portals:
            if isinstance(prt, tuple):
                name, poly = prt
            else:
                name, poly = prt.name, prt.polygon
            self.portals.append((str(name), tuple((float(a), float(b)) for a, b in poly)))
        self.p = params or EventParams()
        self.state: dict[int, str] = {}
        self.last: dict[int, Any] = {}
        self.entered: set[int] = set()
        self.exited: set[int] = set()

    def portal_at(self, x: float, y: float) -> str | None:
        for name, poly in self.portals:
            if _inside(float(x), float(y), poly):
                return name
        if self.p.portal_margin_m > 0:
            for name, poly in self.portals:
                if _dist_to_polygon(x, y, poly) <= self.p.portal_margin_m:
                    return name
        return None

    def frame(self, t_ns: int, tracks: Iterable[Any], ended: Iterable[Any] = (), frame: int = 0) -> list[Event]:
        out: list[Event] = []
        for tr in tracks:
            tid = int(tr.id)
            self.last[tid] = tr
            if tid not in self.entered:
                self.entered.add(tid)
                portal = self.portal_at(tr.first_x, tr.first_y)
                if portal is not None:
                    out.append(Event(int(tr.first_ns), tid, "enter", tr.first_x, tr.first_y, tr.heading, portal, frame))
            if self.state.get(tid) != tr.state:
                self.state[tid] = tr.state
                out.append(Event(int(t_ns), tid, tr.state, tr.x, tr.y, tr.heading, "", frame))
        for tr in ended:
            if isinstance(tr, int | np.integer):  # an id: its last reported state stands for it
                if int(tr) not in self.last:
                    continue
                tr = self.last[int(tr)]
            out.extend(self._end(tr, frame))
        out.sort(key=lambda e: e.t_ns)
        return out

    def _end(self, tr: Any, frame: int) -> list[Event]:
        tid = int(tr.id)
        if tid in self.exited:
            return []
        self.exited.add(tid)
        self.state.pop(tid, None)
        last = self.last.pop(tid, tr)
        self.entered.discard(tid)
        portal = self.portal_at(tr.last_x, tr.last_y)
        if portal is None:
            return []
        heading = getattr(last, "heading", tr.heading)
        return [Event(int(tr.last_ns), tid, "exit", tr.last_x, tr.last_y, heading, portal, frame)]

    def flush(self, frame: int = 0) -> list[Event]:
        """End of input: the tracks still alive end at their last detection."""
        out = []
        for tid in sorted(self.last):
            out.extend(self._end(self.last[tid], frame))
        return out
