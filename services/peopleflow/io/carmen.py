"""CARMEN robot logs (Radish "corrected" logs, MIT Killian Court): FLASER and ROBOTLASER1.

Plain text, gzip'd text or a .zip holding one log (killian.g2o.zip), one record a
line. `#` comments, PARAM, ODOM, NEFF, RLASER, VERTEX_SE2/EDGE_SE2 and every other
record are skipped (the ODOM lines of the corrected logs are zeros; the robot
pose travels with each laser record instead).

    FLASER n r1..rn x y theta odom_x odom_y odom_theta timestamp host logger_timestamp
    ROBOTLASER1 laser_type start_angle fov angle_res max_range accuracy remission_mode
        n r1..rn n_rem rem1..rem_n_rem laser_x laser_y laser_theta robot_x robot_y robot_theta
        tv rv forward side turn timestamp host logger_timestamp

Each laser record yields an Odom (the robot pose, frame "odom") and then the Scan,
both stamped with the record's `timestamp` (float seconds -> ns). FLASER beams
cover 180 deg from -90 deg. Ranges <= 0 or >= the maximum range (ROBOTLASER1's
max_range; for FLASER the log's PARAM robot_front_laser_max, else 80 m: SICK
LMS2xx logs write 81.83/81.91 for no return) become NaN. Stamps that jitter
backwards are reordered within 1 s (reported and counted as backwards).
"""

from __future__ import annotations

import io
import math
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from .records import Odom, ReadStats, Scan, Transform
from .textlog import Report, ScanGate, open_text
from .timestamps import seconds_to_ns

FLASER_MAX_RANGE = 80.0
# CARMEN stamps are IPC receive times and jitter by up to ~0.15 s (intel: 4 FLASER
# records stamped before their predecessor): re-sort within this window
REORDER_WINDOW_NS = 1_000_000_000
LASER_RECORDS = ("FLASER", "ROBOTLASER1")


def open_carmen(path: str | Path) -> TextIO:
    """Open a CARMEN log as streamed text: plain, gzip'd, or the one log inside a .zip."""
    p = Path(path)
    if zipfile.is_zipfile(p):
        zf = zipfile.ZipFile(p)
        # macOS archivers add __MACOSX/._name resource forks: not logs
        members = [
            m for m in zf.infolist()
            if not m.is_dir() and not m.filename.startswith("__MACOSX/") and not Path(m.filename).name.startswith("._")
        ]
        if len(members) != 1:
            names = ", ".join(m.filename for m in members) or "none"
            zf.close()
            raise ValueError(f"{p}: expected one log in the zip archive, found {len(members)} ({names})")
        raw = zf.open(members[0])
        text = io.TextIOWrapper(raw, encoding="utf-8", errors="replace", newline=None)
        # keep the archive open as long as the member stream; closing the text closes both
        orig_close = text.close

        def close() -> None:
            orig_close()
            zf.close()

        text.close = close  # type: ignore[method-assign]
        return text
    return open_text(p)


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _relative(parent: tuple[float, float, float], child: tuple[float, float, float]) -> tuple[float, float, float]:
    """Pose of `child` in the frame of `parent` (both in one world frame)."""
    px, py, pt = parent
    dx, dy = child[0] - px, child[1] - py
    c, s = math.cos(pt), math.sin(pt)
    return c * dx + s * dy, -s * dx + c * dy, _wrap(child[2] - pt)


def read_carmen(
    path: str | Path,
    report: Report | None = None,
    stats: ReadStats | None = None,
    label: str | None = None,
    range_max: float | None = None,
) -> Iterator[Scan | Odom]:
    """Stream Odom + Scan records of the FLASER / ROBOTLASER1 lines of a CARMEN log.

    `range_max` overrides the maximum range the log gives (see module doc).
    """
    gate = ScanGate(label if label is not None else str(path), report, stats, reorder_ns=REORDER_WINDOW_NS)
    st = gate.stats
    flaser_max = FLASER_MAX_RANGE
    with open_carmen(path) as f:
        for lineno, line in enumerate(f, 1):
            st.lines += 1
            head = line[:12]
            if not head.strip():
                st.empty += 1
                continue
            if line.startswith("PARAM robot_front_laser_max "):
                try:
                    flaser_max = float(line.split()[2])
                except (IndexError, ValueError):
                    gate.bad(lineno, "PARAM robot_front_laser_max: not a number")
                continue
            if not (head.startswith("FLASER ") or head.startswith("ROBOTLASER1 ")):
                continue
            fields = line.split()
            try:
                if fields[0] == "FLASER":
                    rec = _flaser(fields, range_max if range_max is not None else flaser_max)
                else:
                    rec = _robotlaser(fields, range_max)
            except ValueError as e:
                gate.bad(lineno, f"{fields[0]}: {e}")
                continue
            stamp, ranges, a_min, a_inc, r_max, robot = rec
            scan = Scan(
                stamp_ns=stamp,
                angle_min=a_min,
                angle_increment=a_inc,
                ranges=ranges,
                range_max=r_max,
                range_min=0.0,
                line=lineno,
            )
            # the robot pose first: a consumer holding it can place the scan at once
            yield from gate.push(Odom(stamp_ns=stamp, x=robot[0], y=robot[1], yaw=robot[2]))
            yield from gate.push(scan)
        yield from gate.drain()


def _floats(fields: list[str], start: int, count: int, what: str) -> np.ndarray:
    try:
        a = np.array(fields[start : start + count], dtype=np.float64)
    except ValueError:
        for i, t in enumerate(fields[start : start + count]):
            try:
                float(t)
            except ValueError:
                raise ValueError(f"field {start + i + 1} ({what}) is not a number: {t[:20]!r}") from None
        raise
    if not np.isfinite(a).all():
        i = int(np.argmin(np.isfinite(a)))
        raise ValueError(f"field {start + i + 1} ({what}) is not finite: {fields[start + i]!r}")
    return a


def _count(fields: list[str], i: int, what: str) -> int:
    try:
        n = int(fields[i])
    except (IndexError, ValueError):
        raise ValueError(f"field {i + 1} ({what}) is not a count") from None
    if n < 0:
        raise ValueError(f"field {i + 1} ({what}) is negative")
    return n


def _stamp(text: str, num: int) -> int:
    try:
        return seconds_to_ns(text)
    except (ValueError, OverflowError):
        raise ValueError(f"field {num} (timestamp) is not a time: {text[:20]!r}") from None


def _ranges(r: np.ndarray, r_max: float) -> np.ndarray:
    out = r.astype(np.float32)
    out[(r <= 0.0) | (r >= r_max)] = np.nan
    return out


def _flaser(fields: list[str], r_max: float):
    n = _count(fields, 1, "n")
    expected = n + 11
    if len(fields) != expected:
        raise ValueError(f"expected {expected} fields for {n} beams, got {len(fields)}")
    r = _floats(fields, 2, n, "range")
    poses = _floats(fields, 2 + n, 6, "pose")
    stamp = _stamp(fields[8 + n], 9 + n)
    # 181/361 readings span the 180 deg inclusive of both ends; 180/360 start at -90 deg
    # and step 180/n (as the Radish logs and the Killian ROBOTLASER1 angle_res agree)
    a_inc = math.pi / (n - 1) if n % 2 == 1 and n > 1 else math.pi / max(n, 1)
    return stamp, _ranges(r, r_max), -math.pi / 2, a_inc, r_max, (poses[3], poses[4], poses[5])


def _robotlaser(fields: list[str], r_max_override: float | None):
    if len(fields) < 9:
        raise ValueError(f"truncated record ({len(fields)} fields)")
    head = _floats(fields, 2, 5, "laser config")  # start_angle fov angle_res max_range accuracy
    n = _count(fields, 8, "n")
    n_rem = _count(fields, 9 + n, "n_remissions") if len(fields) > 9 + n else -1
    if n_rem < 0:
        raise ValueError(f"truncated record ({len(fields)} fields for {n} beams)")
    expected = 9 + n + 1 + n_rem + 14
    if len(fields) != expected:
        raise ValueError(f"expected {expected} fields for {n} beams, got {len(fields)}")
    r = _floats(fields, 9, n, "range")
    tail = 10 + n + n_rem
    poses = _floats(fields, tail, 6, "pose")
    stamp = _stamp(fields[tail + 11], tail + 12)
    r_max = r_max_override if r_max_override is not None else float(head[3])
    return stamp, _ranges(r, r_max), float(head[0]), float(head[2]), r_max, (poses[3], poses[4], poses[5])


def carmen_static_pose(path: str | Path, base_frame: str = "base_link") -> Transform | None:
    """The laser's pose on the robot, from the first laser record (laser pose relative to robot pose).

    None when the log holds no laser record.
    """
    with open_carmen(path) as f:
        for line in f:
            if not (line.startswith("FLASER ") or line.startswith("ROBOTLASER1 ")):
                continue
            fields = line.split()
            try:
                if fields[0] == "FLASER":
                    n = int(fields[1])
                    p = [float(v) for v in fields[2 + n : 8 + n]]
                    laser, robot = p[0:3], p[3:6]
                else:
                    n = int(fields[8])
                    n_rem = int(fields[9 + n])
                    t = 10 + n + n_rem
                    p = [float(v) for v in fields[t : t + 6]]
                    laser, robot = p[0:3], p[3:6]
            except (IndexError, ValueError):
                continue
            x, y, yaw = _relative(tuple(robot), tuple(laser))
            return Transform(parent=base_frame, child="laser", x=x, y=y, yaw=yaw)
    return None
