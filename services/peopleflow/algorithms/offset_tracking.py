"""Live refinement of one sensor's clock offset against the reference (pure: no bus, no clock,
no files, no threads).

Feed every scan of both sensors with `OffsetTracker.add`; when `ready()`, one refinement
is `take()` (a snapshot of the last `window_s` of both sensors' foreground, cheap: on the
caller's thread), `estimate(job, params)` (the fine levels of the temporal correlation
around the current offset, up to a second of work: anywhere, it reads only the job) and
`accept(job, found)` (the new offset, smoothed by `gain`, and the drift fitted over the
accepted estimates; on the caller's thread again). `refine()` does all three at once.

The split is what makes a refinement safe off the event loop: the tracker's buffers keep
changing while it runs, the job's snapshot does not.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import background as bg
from . import temporal


@dataclass
class RefineParams:
    window_s: float = 60.0
    every_s: float = 20.0
    max_step_ms: float = 200.0
    min_score: float = 0.2
    gain: float = 0.5
    learn_scans: int = 500
    fg_push_m: float = 0.045


Stamped = tuple[tuple[int, np.ndarray], ...]  # (stamp ns, foreground points (N, 2)) per scan, oldest first


@dataclass(frozen=True)
class RefineJob:
    """What one refinement works on, taken from the tracker at one moment."""

    reference: Stamped
    sensor: Stamped
    offset_ms: float  # the sensor's offset when the job was taken: the search is centred on it


def estimate(job: RefineJob, params: RefineParams) -> float | None:
    """The offset (ms) the job's data shows, or None when it shows none clearly enough."""
    fa, fb = _foreground(job.reference), _foreground(job.sensor)
    if fa is None or fb is None:
        return None
    try:
        res = temporal.foreground_offset(fa, fb, center_s=job.offset_ms / 1e3,
                                         max_offset_s=params.max_step_ms / 1e3, min_overlap=0.5)
    except ValueError:
        return None
    if res.score < params.min_score or res.warnings:
        return None
    return float(res.offset_ms)


def _foreground(scans: Stamped) -> temporal.Foreground | None:
    if len(scans) < 10:
        return None
    stamps = np.array([s for s, _ in scans], dtype=np.int64)
    idx = np.concatenate([np.full(len(xy), i) for i, (_, xy) in enumerate(scans)])
    xy = np.vstack([xy for _, xy in scans])
    return temporal.Foreground(stamps, idx.astype(np.int64), xy)


class OffsetTracker:
    """Live refinement of one sensor's clock offset against the reference (see the module)."""

    def __init__(self, sensor: str, reference: str, cal: dict[str, dict[str, float]],
                 models: dict[str, bg.BackgroundModel | None], params: RefineParams):
        self.sensor, self.reference, self.params = sensor, reference, params
        self.cal = cal
        self.models = dict(models)
        self.learn: dict[str, list[np.ndarray]] = {reference: [], sensor: []}
        self.buf: dict[str, deque[tuple[int, np.ndarray]]] = {reference: deque(), sensor: deque()}
        self.last_refine_ns: int | None = None
        self.history: list[tuple[float, float]] = []  # (reference time s, accepted offset ms)
        self.drift_ppm: float | None = None

    def add(self, sid: str, stamp_ns: int, angle_min: float, angle_increment: float, ranges: np.ndarray) -> None:
        if sid not in self.buf:
            return
        m = self.models.get(sid)
        if m is None or len(m.mean) != len(ranges):
            self.learn[sid].append(np.asarray(ranges, dtype=np.float32))
            if len(self.learn[sid]) >= self.params.learn_scans:
                self.models[sid] = bg.fit(np.stack(self.learn[sid]), angle_min, angle_increment)
                self.learn[sid] = []
            return
        q = self.buf[sid]
        # a fresh array per scan, never changed after: a job's snapshot may share it
        q.append((int(stamp_ns), self._points(sid, m, angle_min, angle_increment, ranges)))
        while q and q[-1][0] - q[0][0] > self.params.window_s * 1e9:
            q.popleft()

    def _points(self, sid: str, m: bg.BackgroundModel, angle_min: float, angle_increment: float,
                ranges: np.ndarray) -> np.ndarray:
        """The scan's foreground points in the site frame (the calibrated pose)."""
        fg = bg.foreground_mask(m, ranges, k=3.0, min_gap=0.15)
        if not fg.any():
            return np.zeros((0, 2))
        a = angle_min + angle_increment * np.nonzero(fg)[0]
        r = np.asarray(ranges, dtype=np.float64)[fg] + self.params.fg_push_m
        from . import icp  # scipy: loaded only once there are scans to align

        c = self.cal.get(sid, {})
        return icp.transform(np.column_stack([r * np.cos(a), r * np.sin(a)]),
                             (c.get("x", 0.0), c.get("y", 0.0), c.get("yaw", 0.0)))

    def ready(self) -> bool:
        q = self.buf[self.sensor]
        if not q or not self.buf[self.reference]:
            return False
        newest = q[-1][0]
        if self.last_refine_ns is None:
            return newest - q[0][0] >= min(self.params.every_s, self.params.window_s) * 1e9
        return newest - self.last_refine_ns >= self.params.every_s * 1e9

    def take(self) -> RefineJob:
        """A snapshot for one refinement (call when ready()); the next is due `every_s` later."""
        q = self.buf[self.sensor]
        self.last_refine_ns = q[-1][0]
        return RefineJob(tuple(self.buf[self.reference]), tuple(q), float(self.cal[self.sensor]["time_offset_ms"]))

    def accept(self, job: RefineJob, found_ms: float | None) -> float | None:
        """The new offset (ms) from a job's estimate, smoothed by `gain` (None: no change);
        the drift is refitted over the accepted estimates."""
        if found_ms is None:
            return None
        new_ms = job.offset_ms + self.params.gain * (found_ms - job.offset_ms)
        t_ref_s = float(job.sensor[-1][0]) / 1e9 + new_ms / 1e3
        self.history.append((t_ref_s, found_ms))
        if len(self.history) >= 3:
            t, o = np.array(self.history).T
            if np.ptp(t) > 0:
                slope = np.polyfit(t - t[0], o, 1)[0]  # ms per s
                self.drift_ppm = float(slope * 1e3)  # 1 ms/s = 1000 ppm
        return new_ms

    def refine(self) -> float | None:
        """One refinement now, all on this thread (call when ready())."""
        job = self.take()
        return self.accept(job, estimate(job, self.params))
