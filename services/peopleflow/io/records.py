"""The records that readers yield and replayers publish: plain data, no I/O."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class Scan:
    """One laser scan. `ranges` are float32 metres, NaN = no return."""

    stamp_ns: int  # when the scan was taken, on the producing host's clock
    angle_min: float  # radians, sensor frame (x forward, counter-clockwise)
    angle_increment: float  # radians
    ranges: np.ndarray
    range_max: float = float("nan")
    range_min: float = 0.0
    intensities: np.ndarray | None = None
    line: int = 0  # 1-based line (or message index) in the source file, for reports


@dataclass(slots=True)
class Odom:
    """Pose of a mobile platform in its odometry frame."""

    stamp_ns: int
    x: float
    y: float
    yaw: float
    vx: float = 0.0
    wz: float = 0.0
    frame: str = "odom"
    child_frame: str = "base_link"


@dataclass(slots=True)
class Transform:
    """A static transform parent -> child (x, y, yaw), e.g. base_link -> laser."""

    parent: str
    child: str
    x: float
    y: float
    yaw: float


@dataclass
class ReadStats:
    """What a reader met on the way: counted, and shown by `inspect` and run summaries."""

    lines: int = 0
    scans: int = 0
    bad: int = 0
    empty: int = 0
    duplicates: int = 0
    backwards: int = 0
    beams: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    problems: list[str] = field(default_factory=list)  # first few report lines, for summaries
