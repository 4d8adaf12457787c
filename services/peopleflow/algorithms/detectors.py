"""Per-sensor detectors behind one interface (pure).

A detector turns one scan into the points that may belong to people, in the sensor
frame, with a score per point (per segment for segment-based detectors: every point of
a segment carries its segment's score). Several detectors implement `Detector`; the
site file picks one per sensor (`detector = "background" | "segments"`; default:
background for a fixed sensor, segments for a mobile one). A boosted segment classifier
(roadmap) is one more class with the same `detect`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from . import foreground as fg
from . import segments as sg
from .params import from_dict


@dataclass(slots=True)
class Detection:
    """What a detector found in one scan (sensor frame)."""

    points: np.ndarray  # (N, 2) float64 metres
    beams: np.ndarray  # (N,) int32 beam index of each point
    scores: np.ndarray  # (N,) float32 in [0, 1]
    segments: np.ndarray  # (N,) int32 segment / blob of each point
    legs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) leg centres if known
    ready: bool = True  # False while a detector is still learning (no output yet)

    @classmethod
    def empty(cls, ready: bool = True) -> Detection:
        z = np.zeros(0, dtype=np.int32)
        return cls(np.zeros((0, 2)), z, np.zeros(0, dtype=np.float32), z.copy(), ready=ready)

    def __len__(self) -> int:
        return len(self.points)


@runtime_checkable
class Detector(Protocol):
    name: str

    def detect(self, ranges: np.ndarray, angles: np.ndarray) -> Detection: ...


def detect_many(detector: Detector, ranges: np.ndarray, angles: np.ndarray) -> list[Detection]:
    """Each row of a (B, beams) stack of one sensor's scans, in order; a detector that can
    do a whole stack at once (BackgroundDetector.detect_many) does, any other one scan by scan."""
    many = getattr(detector, "detect_many", None)
    if many is not None:
        return many(ranges, angles)
    return [detector.detect(r, angles) for r in ranges]


@dataclass(frozen=True)
class BackgroundParams:
    learn_scans: int = 100  # without a saved model: scans learnt before detecting
    update: bool = False  # slow gated on-line update of the model (background.update)
    update_rate: float = 0.002
    # A saved model's UNKNOWN beams (mostly no return) that do return one steady range
    # (a wall at grazing incidence with many dropouts) would make a permanent false person:
    # from the first fill_scans scans, such a beam takes that range when it holds at
    # least fill_fraction of them.
    fill_unknown: bool = True
    fill_scans: int = 250
    fill_fraction: float = 0.4


class BackgroundDetector:
    """Foreground against a per-beam background model (fixed sensors).

    `model` is anything with per-beam `mean` and `std` arrays (e.g.
    peopleflow.algorithms.background.BackgroundModel). Without one, the first
    `learn_scans` scans are learnt (background.fit) and nothing is detected meanwhile.
    """

    name = "background"

    def __init__(
        self,
        model: Any | None = None,
        params: fg.ForegroundParams | None = None,
        bg: BackgroundParams | None = None,
        range_max: float = 30.0,
    ):
        self.model = model
        self.params = params or fg.ForegroundParams()
        self.bg = bg or BackgroundParams()
        self.range_max = range_max
        self._learning: list[np.ndarray] = []
        # the saved model's unknown beams, and their ranges in the first fill_scans scans
        self._unknown = np.flatnonzero(np.isnan(np.asarray(model.mean))) if model is not None else np.zeros(0, np.intp)
        self._filling: list[np.ndarray] | None = [] if (self.bg.fill_unknown and self._unknown.size) else None

    def _fill_unknown(self, angles: np.ndarray) -> None:
        from .background import fit

        inc = float(angles[1] - angles[0]) if len(angles) > 1 else 0.0
        stack = np.stack(self._filling)
        self._filling = None
        # only the unknown beams are fitted (a beam's fit is its own): 31 of the hall's
        # 1,081 take 3 ms, where all of them held a live frame up for 86 ms
        new = fit(stack, float(angles[0]), inc, range_max=self.range_max, unknown_fraction=1.0,
                  min_fraction=self.bg.fill_fraction)
        beams = self._unknown
        take = np.isnan(self.model.mean[beams]) & np.isfinite(new.mean)
        if take.any():
            self.model.mean[beams[take]] = new.mean[take]
            self.model.std[beams[take]] = new.std[take]

    @property
    def ready(self) -> bool:
        return self.model is not None

    def _fit(self, angles: np.ndarray) -> None:
        from .background import fit

        inc = float(angles[1] - angles[0]) if len(angles) > 1 else 0.0
        self.model = fit(np.stack(self._learning), float(angles[0]), inc, range_max=self.range_max, unknown_fraction=0.95)
        self._learning = []

    def detect(self, ranges: np.ndarray, angles: np.ndarray) -> Detection:
        r = np.asarray(ranges, dtype=np.float32)
        if self.model is not None and len(self.model.mean) != len(r):
            raise fg.ScanMismatch(f"scan has {len(r)} beams, background model {len(self.model.mean)}")
        if self.model is None:
            self._learning.append(r.copy())
            if len(self._learning) >= self.bg.learn_scans:
                self._fit(np.asarray(angles))
            return Detection.empty(ready=False)
        if self._filling is not None:
            self._filling.append(r[self._unknown])
            if len(self._filling) >= self.bg.fill_scans:
                self._fill_unknown(np.asarray(angles))
        pts, beams, labels = fg.foreground(r, angles, self.model.mean, self.model.std, self.params)
        if self.bg.update:
            from .background import update

            mask = np.zeros(len(r), dtype=bool)
            mask[beams] = True
            update(self.model, r, mask, rate=self.bg.update_rate)
        return Detection(pts, beams, np.ones(len(pts), dtype=np.float32), labels)

    def detect_many(self, ranges: np.ndarray, angles: np.ndarray) -> list[Detection]:
        r = np.asarray(ranges, dtype=np.float32)
        if self.model is None or self._filling is not None or self.bg.update:
            return [self.detect(row, angles) for row in r]  # the model changes from scan to scan
        found = fg.foreground_many(r, angles, self.model.mean, self.model.std, self.params)
        # every point scores 1: views of one read-only array, not an array per scan
        ones = np.ones(max((len(pts) for pts, _, _ in found), default=0), dtype=np.float32)
        ones.flags.writeable = False
        return [Detection(pts, beams, ones[:len(pts)], labels) for pts, beams, labels in found]


class SegmentDetector:
    """Legs from jump-distance segments (mobile sensors: no background model)."""

    name = "segments"

    def __init__(self, params: sg.SegmentParams | None = None):
        self.params = params or sg.SegmentParams()
        self.ready = True

    def detect(self, ranges: np.ndarray, angles: np.ndarray) -> Detection:
        p = self.params
        seg = sg.segment(ranges, angles, p)
        if seg.count == 0:
            return Detection.empty()
        ok, centres = sg.leg_segments(seg, ranges, p)
        legs = np.flatnonzero(ok)
        seg_score = np.zeros(seg.count, dtype=np.float32)
        seg_score[legs] = p.lone_score
        for i, j in sg.pair_legs(centres[legs], p.pair_m):
            seg_score[legs[i]] = seg_score[legs[j]] = p.paired_score
        keep = ok[seg.labels]
        # renumber kept segments 0..K-1 in the order of their legs
        new_id = np.full(seg.count, -1, dtype=np.int32)
        new_id[legs] = np.arange(len(legs), dtype=np.int32)
        return Detection(
            seg.xy[keep], seg.beams[keep], seg_score[seg.labels[keep]], new_id[seg.labels[keep]], centres[legs]
        )


DETECTORS: dict[str, Callable[..., Detector]] = {
    "background": BackgroundDetector,
    "segments": SegmentDetector,
}


def make_detector(kind: str, params: dict[str, Any] | None = None, model: Any | None = None, range_max: float = 30.0) -> Detector:
    """The detector a site file names for a sensor.

    `params` is the [fusion] table: its sub-tables [fusion.foreground] (ForegroundParams
    and BackgroundParams) and [fusion.segments] (SegmentParams) tune the detectors.
    """
    params = params or {}
    if kind == "background":
        t = params.get("foreground", {})
        return BackgroundDetector(model, from_dict(fg.ForegroundParams, t), from_dict(BackgroundParams, t), range_max)
    if kind == "segments":
        return SegmentDetector(from_dict(sg.SegmentParams, params.get("segments", {})))
    raise ValueError(f"unknown detector {kind!r} (expected one of {', '.join(DETECTORS)})")
