"""The per-sensor and per-frame pieces of the detection chain that every stage shares
(pure: arrays in, arrays out): a sensor's detection and its pose into the site frame
(`SensorStage`), both clustering levels over a batch of frames (`people_of_frames`), and
the stage parameters of a site (`Params`). The stages that string them together are in
`peopleflow/stages.py`, the in-process chain in `peopleflow/chain.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .detectors import Detection, Detector, detect_many
from .events import EventParams
from .fusion import (
    FreeSpace,
    FusedFrame,
    FusionParams,
    OdomBuffer,
    SensorPoints,
    apply_pose,
    compose,
)
from .params import from_dict
from .people import ClusterParams, Person, cluster_legs_frames, group_legs_frames
from .tracker import TrackerParams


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
        dets = detect_many(self.detector, ranges, angles, stamps_ns)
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
