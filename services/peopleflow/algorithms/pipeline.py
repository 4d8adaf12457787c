"""The whole detection-and-tracking chain in one process, no bus (pure: records in, rows out).

The services run the same steps split over processes (fusion: detectors, transforms,
fusion, both clustering levels; tracking: the tracker; events: the event detector);
this module strings them together for tools/eval_sim.py, the tests and anyone who wants
tracks from scans in a script:

    chain = Chain.from_site(site, calibration, backgrounds)
    for sensor_id, scan, seq in time_ordered_scans:
        chain.add_scan(sensor_id, scan, seq)
    chain.finish()
    chain.tracks, chain.events, chain.detections   # rows as in tracks/events/detections.csv
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .detectors import Detection, Detector, detect_many, make_detector
from .events import Event, EventDetector, EventParams
from .fusion import (
    FreeSpace,
    FusedFrame,
    Fuser,
    FusionParams,
    OdomBuffer,
    SensorPoints,
    apply_pose,
    compose,
    inverse_pose,
    visible,
)
from .params import from_dict
from .people import ClusterParams, Person, cluster_legs_frames, group_legs_frames
from .tracker import Tracker, TrackerParams, TrackOut


@dataclass
class SensorCal:
    """Calibrated pose (site frame, or the mount on the platform for a mobile sensor) and offset."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    time_offset_ms: float = 0.0


@dataclass
class Params:
    fusion: FusionParams = field(default_factory=FusionParams)
    clustering: ClusterParams = field(default_factory=ClusterParams)
    tracking: TrackerParams = field(default_factory=TrackerParams)
    events: EventParams = field(default_factory=EventParams)
    fusion_table: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_site(cls, site: Any) -> Params:
        return cls(
            from_dict(FusionParams, site.params("fusion")),
            from_dict(ClusterParams, site.params("clustering")),
            from_dict(TrackerParams, site.params("tracking")),
            from_dict(EventParams, site.params("events")),
            site.params("fusion"),
        )


class SensorStage:
    """One sensor: detector, clock offset and pose into the site frame."""

    def __init__(self, sensor_id: str, detector: Detector, cal: SensorCal, mobile: bool = False):
        self.id = sensor_id
        self.detector = detector
        self.cal = cal
        self.mobile = mobile
        self.odom = OdomBuffer() if mobile else None
        self._angles: np.ndarray | None = None
        self._akey: tuple[float, float, int] | None = None

    def t_ref(self, stamp_ns: int) -> int:
        return int(stamp_ns + round(self.cal.time_offset_ms * 1e6))

    def angles(self, angle_min: float, angle_increment: float, n: int) -> np.ndarray:
        key = (angle_min, angle_increment, n)
        if key != self._akey:
            self._angles = angle_min + angle_increment * np.arange(n)
            self._akey = key
        assert self._angles is not None
        return self._angles

    def pose_at(self, t_ref_ns: int) -> tuple[float, float, float] | None:
        """The sensor's pose in the site frame at a time (mobile: odometry ∘ mount)."""
        mount = (self.cal.x, self.cal.y, self.cal.yaw)
        if not self.mobile:
            return mount
        assert self.odom is not None
        base = self.odom.at(t_ref_ns)
        return None if base is None else compose(base, mount)

    def process(self, stamp_ns: int, ranges: np.ndarray, angle_min: float, angle_increment: float, seq: int) -> tuple[SensorPoints, Detection]:
        return self.process_many([stamp_ns], np.asarray(ranges)[None, :], angle_min, angle_increment, [seq])[0]

    def process_many(self, stamps_ns: list[int], ranges: np.ndarray, angle_min: float, angle_increment: float,
                     seqs: list[int]) -> list[tuple[SensorPoints, Detection]]:
        """A (B, beams) stack of this sensor's scans (one geometry) -> per scan its points in the
        site frame and its detection; --fast hands over a whole batch at once."""
        angles = self.angles(angle_min, angle_increment, ranges.shape[1])
        dets = detect_many(self.detector, ranges, angles)
        bins, bin_inc = FreeSpace.bin_ranges(ranges, angle_increment)
        times = [self.t_ref(s) for s in stamps_ns]
        poses = [self.pose_at(t) for t in times] if self.mobile else [self.pose_at(0)] * len(dets)
        if self.mobile:
            site = [apply_pose(d.points, *pose) if pose is not None and len(d) else np.zeros((0, 2))
                    for d, pose in zip(dets, poses, strict=True)]
        else:  # one pose for the whole stack: all points in one transform
            cuts = np.cumsum([0] + [len(d) for d in dets]).tolist()
            moved = apply_pose(np.concatenate([d.points for d in dets]), *poses[0])
            site = [moved[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]  # np.split, without its overhead
        out = []
        for i, (det, pose) in enumerate(zip(dets, poses, strict=True)):
            if pose is None:  # a mobile sensor before its first odometry: nowhere to put the points
                out.append((SensorPoints(self.id, times[i], seqs[i], np.zeros((0, 2)), np.zeros(0, np.float32)), det))
                continue
            free = FreeSpace(pose[0], pose[1], pose[2], angle_min, bin_inc, bins[i], self.id) if det.ready else None
            out.append((SensorPoints(self.id, times[i], seqs[i], site[i], det.scores, free), det))
        return out


def people_of_frames(frames: list[FusedFrame], cp: ClusterParams) -> list[list[Person]]:
    """Both clustering levels, for a batch of frames at once (each frame as if alone)."""
    legs = cluster_legs_frames([f.points for f in frames], [f.scores for f in frames],
                               [f.sensor_of for f in frames], [f.sensors for f in frames], cp)
    return group_legs_frames(legs, cp)


@dataclass
class TrackRow:
    t_ms: float
    track_id: int
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    state: str
    sx: float = math.nan
    sy: float = math.nan
    coasting: bool = False


@dataclass
class DetectionRow:
    t_ms: float
    x: float
    y: float
    score: float


class Chain:
    """Detectors -> fusion -> legs -> people -> tracker -> events, in one process."""

    def __init__(self, stages: dict[str, SensorStage], reference: str, portals: Iterable[Any] = (), params: Params | None = None):
        self.p = params or Params()
        self.stages = stages
        self.reference = reference
        self.fuser = Fuser(reference, list(stages), self.p.fusion)
        self.tracker = Tracker(self.p.tracking, self.p.clustering)
        self.events_det = EventDetector(portals, self.p.events)
        self.tracks: list[TrackRow] = []
        self.events: list[Event] = []
        self.detections: list[DetectionRow] = []
        self.frames = 0
        self._last: list[TrackOut] = []

    @classmethod
    def from_site(cls, site: Any, calibration: dict[str, SensorCal] | None = None, backgrounds: dict[str, Any] | None = None, params: Params | None = None) -> Chain:
        params = params or Params.from_site(site)
        calibration = calibration or {}
        backgrounds = backgrounds or {}
        stages = {}
        for s in site.sensors:
            cal = calibration.get(s.id)
            if cal is None:
                pose = s.pose
                cal = SensorCal(pose.x, pose.y, pose.yaw, 0.0) if pose else SensorCal()
            det = make_detector(s.detector, params.fusion_table, backgrounds.get(s.id), s.range_max)
            stages[s.id] = SensorStage(s.id, det, cal, s.mobile)
        return cls(stages, site.reference.id, site.portals, params)

    def add_odom(self, sensor_id: str, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        st = self.stages[sensor_id]
        if st.odom is not None:
            st.odom.add(st.t_ref(stamp_ns), x, y, yaw)

    def add_scan(self, sensor_id: str, scan: Any, seq: int) -> None:
        sp, _ = self.stages[sensor_id].process(scan.stamp_ns, scan.ranges, scan.angle_min, scan.angle_increment, seq)
        if sp is not None:
            self.fuser.add(sp)
        self._run(self.fuser.poll(motion=self._motion()))

    def end_sensor(self, sensor_id: str) -> None:
        self.fuser.end(sensor_id)
        self._run(self.fuser.poll(motion=self._motion()))

    def finish(self) -> None:
        self._run(self.fuser.poll(flush=True, motion=self._motion()))
        for tr in self.tracker.flush():
            self.events.extend(self.events_det._end(tr, self.frames))
        self.events.extend(self.events_det.flush(self.frames))

    def _motion(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self._last:
            return None
        return (np.array([[t.x, t.y] for t in self._last]), np.array([[t.vx, t.vy] for t in self._last]))

    def _run(self, frames: list[FusedFrame]) -> None:
        for fr, people in zip(frames, people_of_frames(frames, self.p.clustering), strict=True):
            t_ms = fr.t_ns / 1_000_000
            ref_pose = self.stages[self.reference].pose_at(fr.t_ns) if self.stages[self.reference].mobile else None
            for d in people:
                self.detections.append(DetectionRow(t_ms, d.x, d.y, d.score))
            free = fr.free
            out, ended = self.tracker.step(fr.t_ns, people, (lambda xy, free=free: visible(free, xy)) if free else None)
            self._last = out
            for tr in out:
                sx = sy = math.nan
                if ref_pose is not None:
                    sx, sy = inverse_pose(np.array([[tr.x, tr.y]]), *ref_pose)[0]
                self.tracks.append(TrackRow(t_ms, tr.id, tr.x, tr.y, tr.vx, tr.vy, tr.heading, tr.state, sx, sy, tr.coasting))
            self.events.extend(self.events_det.frame(fr.t_ns, out, ended, fr.frame))
            self.frames += 1


def run_scans(chain: Chain, scans: dict[str, list[Any]]) -> Chain:
    """Feed every sensor's scans in reference-time order (as a --fast replay would), then finish."""
    order = []
    for sid, lst in scans.items():
        st = chain.stages[sid]
        order.extend((st.t_ref(sc.stamp_ns), sid, i) for i, sc in enumerate(lst))
    order.sort()
    for _, sid, i in order:
        chain.add_scan(sid, scans[sid][i], i)
    for sid in scans:
        chain.end_sensor(sid)
    chain.finish()
    return chain


def write_csvs(chain: Chain, out_dir: str | Path) -> None:
    """tracks.csv, events.csv, detections.csv in the contract's format (for in-process runs)."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    mobile = any(not math.isnan(r.sx) for r in chain.tracks)
    with open(d / "tracks.csv", "w", encoding="utf-8") as f:
        f.write("t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state" + (",sx_m,sy_m" if mobile else "") + "\n")
        for r in chain.tracks:
            extra = f",{r.sx:.3f},{r.sy:.3f}" if mobile else ""
            f.write(f"{_ms(r.t_ms)},{r.track_id},{r.x:.3f},{r.y:.3f},{r.vx:.3f},{r.vy:.3f},{r.heading:.4f},{r.state}{extra}\n")
    with open(d / "events.csv", "w", encoding="utf-8") as f:
        f.write("t_ms,track_id,event,x_m,y_m,angle_rad,portal\n")
        for e in sorted(chain.events, key=lambda e: (e.t_ns, e.track_id)):
            f.write(f"{_ms(e.t_ns / 1_000_000)},{e.track_id},{e.event},{e.x:.3f},{e.y:.3f},{e.angle:.4f},{e.portal}\n")
    with open(d / "detections.csv", "w", encoding="utf-8") as f:
        f.write("t_ms,x_m,y_m,score\n")
        for r in chain.detections:
            f.write(f"{_ms(r.t_ms)},{r.x:.3f},{r.y:.3f},{r.score:.3f}\n")


def _ms(t_ms: float) -> str:
    """Whole milliseconds without a fraction; fractional ones with up to 6 digits."""
    if abs(t_ms - round(t_ms)) < 1e-7:
        return str(int(round(t_ms)))
    return f"{t_ms:.6f}".rstrip("0").rstrip(".")
