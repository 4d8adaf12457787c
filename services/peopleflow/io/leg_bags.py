"""Labelled scans for the boosted leg detector: the `leg_tracker` bags, and a capture plus a labels CSV.

- `read_positive(path)`: a positive bag of github.com/angusleigh/leg_tracker pairs each
  `/training_scan` (sensor_msgs/LaserScan) one to one, in recording order, with a
  `/leg_cluster_positions` (geometry_msgs/PoseArray: the centres of the leg clusters
  in that scan, sensor frame). Their header stamps cannot pair them (the PoseArrays
  are stamped 0), so the counts must agree.
- `read_negative(path, topic=None)`: a bag without people; `topic` picks one LaserScan
  topic, by default every LaserScan topic of the bag (in name order).
- `read_capture_labels(capture, sensor, labels_csv)`: a user's own capture (MCAP, read
  by io/capture.py) with a CSV of leg positions `t_ms,x_m,y_m` in the sensor frame.
  A row belongs to the scan whose stamp (ms) is nearest, within `tol_ms`; a row with
  `x_m,y_m` empty says that scan holds no people (a negative scan).
- `parse_bag_arg("FILE:TOPIC")` splits the command line's form.

Every scan comes with the scan before it on the same topic (`prev`, `dt_s`) when that one
is at most MAX_GAP_S older and has as many beams, for the mean-speed feature (the
extracted leg_tracker bags keep runs of consecutive scans, 7.5 Hz: nearly every scan has
one).

What the segments of these scans count as (legs, not legs, left out) is the labelling
rule of algorithms/boosted.py (`label_segments`): `legs` None marks a people-free scan,
`labelled_all` a scan whose labels name every leg in it (a user's CSV) rather than the
legs of the leg_tracker labeller's window.

A file that is missing, not a bag, or lacks the topic raises SourceError (a UserError)
with one line naming the file; a bad CSV line names the file and the line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from . import rosbag
from .records import Scan
from .sources import SourceError

SCAN_TOPIC = "/training_scan"
LABEL_TOPIC = "/leg_cluster_positions"
POSEARRAY = "geometry_msgs/msg/PoseArray"
MAX_GAP_S = 0.5  # a previous scan older than this says nothing about speed


@dataclass(slots=True)
class LabelledScan:
    """One scan and what is known about the people in it."""

    ranges: np.ndarray  # (B,) float32 metres, NaN = no return
    angles: np.ndarray  # (B,) float64 radians
    stamp_ns: int
    legs: np.ndarray | None  # (K, 2) leg centres, sensor frame; None: a negative scan (no people)
    prev: np.ndarray | None  # the scan before on the same topic (speed feature), or None
    dt_s: float  # seconds since prev (0 when prev is None)
    source: str  # "file" or "file:topic", for reports
    index: int  # 1-based message index in its topic
    labelled_all: bool = False  # legs lists every leg in the scan (a user's CSV), not a window's


def parse_bag_arg(arg: str) -> tuple[Path, str | None]:
    """`FILE` or `FILE:TOPIC` -> (path, topic or None). A path that exists as given wins."""
    p = Path(arg)
    if p.exists() or ":" not in arg:
        return p, None
    path, _, topic = arg.rpartition(":")
    return Path(path), (topic or None)


def _angles(scan: Scan) -> np.ndarray:
    return scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges), dtype=np.float64)


def _open(path: Path):
    if not path.exists():
        raise SourceError(f"{path}: file not found")
    try:
        return rosbag._reader(path)
    except Exception as e:  # noqa: BLE001 - rosbags raises its own errors for what is no bag
        raise SourceError(f"{path}: cannot read as a ROS bag: {e}") from None


def _find(conns: list, topic: str, msgtype: str, path: Path, what: str) -> list:
    try:
        return rosbag._find(conns, topic, msgtype, path, what)
    except rosbag.BagError as e:
        raise SourceError(str(e)) from None


def _with_prev(scans: list[LabelledScan]) -> None:
    """Give each scan of one topic the scan before it (time order), when recent enough."""
    for before, s in zip(scans, scans[1:], strict=False):
        dt = (s.stamp_ns - before.stamp_ns) * 1e-9
        if 0.0 < dt <= MAX_GAP_S and len(before.ranges) == len(s.ranges):
            s.prev, s.dt_s = before.ranges, dt


def read_positive(path: str | Path, scan_topic: str = SCAN_TOPIC, label_topic: str = LABEL_TOPIC) -> list[LabelledScan]:
    """The labelled scans of a positive `leg_tracker` bag (see the module docstring)."""
    p = Path(path)
    scans: list[Scan | None] = []
    legs: list[np.ndarray] = []
    try:
        with _open(p) as r:
            conns = list(r.connections)
            sc = _find(conns, scan_topic, rosbag.LASERSCAN, p, "LaserScan")
            lc = _find(conns, label_topic, POSEARRAY, p, "PoseArray")
            ids = {id(c) for c in sc}
            for conn, _t, raw in r.messages(connections=sc + lc):
                msg = r.deserialize(raw, conn.msgtype)
                if id(conn) in ids:
                    try:
                        scans.append(rosbag.scan_from_msg(msg, len(scans) + 1))
                    except ValueError:
                        scans.append(None)  # an unusable scan keeps its place in the pairing
                else:
                    legs.append(np.array([(q.position.x, q.position.y) for q in msg.poses], dtype=np.float64).reshape(-1, 2))
    except SourceError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged bag
        raise SourceError(f"{p}: cannot read bag: {e}") from None
    if len(scans) != len(legs):
        raise SourceError(f"{p}: {len(scans)} {scan_topic} messages but {len(legs)} {label_topic}: "
                          "cannot pair them one to one")
    out = [LabelledScan(s.ranges, _angles(s), s.stamp_ns, lg, None, 0.0, str(p), i + 1)
           for i, (s, lg) in enumerate(zip(scans, legs, strict=True)) if s is not None]
    out.sort(key=lambda s: s.stamp_ns)
    _with_prev(out)
    return out


def read_negative(path: str | Path, topic: str | None = None) -> list[LabelledScan]:
    """The scans of a bag without people: of `topic`, or of every LaserScan topic (name order)."""
    p = Path(path)
    try:
        with _open(p) as r:
            conns = list(r.connections)
            if topic is not None:
                topics = [topic]
                _find(conns, topic, rosbag.LASERSCAN, p, "LaserScan")
            else:
                topics = sorted({c.topic for c in conns if c.msgtype == rosbag.LASERSCAN})
                if not topics:
                    have = ", ".join(sorted({c.topic for c in conns})) or "none"
                    raise SourceError(f"{p}: no LaserScan topic (topics: {have})")
    except SourceError:
        raise
    except Exception as e:  # noqa: BLE001
        raise SourceError(f"{p}: cannot read bag: {e}") from None
    out: list[LabelledScan] = []
    for t in topics:
        label = f"{p}:{t}"
        try:
            recs = [s for s in rosbag.read_rosbag(p, t, label=label) if isinstance(s, Scan)]
        except rosbag.BagError as e:
            raise SourceError(str(e)) from None
        except Exception as e:  # noqa: BLE001
            raise SourceError(f"{p}: cannot read bag: {e}") from None
        one = [LabelledScan(s.ranges, _angles(s), s.stamp_ns, None, None, 0.0, label, s.line) for s in recs]
        _with_prev(one)
        out.extend(one)
    return out


def read_labels_csv(path: str | Path) -> dict[float, list[tuple[float, float]]]:
    """`t_ms,x_m,y_m` rows -> {t_ms: [(x, y), ...]}; empty x_m,y_m: a scan without people.

    A header line `t_ms,x_m,y_m` is optional; blank lines and lines starting with '#' are
    skipped. Raises UserError `FILE:LINE: what` at the first bad line."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: file not found")
    out: dict[float, list[tuple[float, float]]] = {}
    try:
        with open(p, newline="", encoding="utf-8") as f:
            for n, row in enumerate(csv.reader(f), start=1):
                cells = [c.strip() for c in row]
                if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
                    continue
                if n == 1 and cells[0] == "t_ms":
                    if cells[:3] != ["t_ms", "x_m", "y_m"]:
                        raise UserError(f"{p}:{n}: header {','.join(cells)!r}: expected t_ms,x_m,y_m")
                    continue
                if len(cells) != 3:
                    raise UserError(f"{p}:{n}: {len(cells)} fields, expected 3 (t_ms,x_m,y_m)")
                try:
                    t = float(cells[0])
                    if not math.isfinite(t):
                        raise ValueError
                except ValueError:
                    raise UserError(f"{p}:{n}: t_ms {cells[0]!r} is not a number") from None
                legs = out.setdefault(t, [])
                if cells[1] == "" and cells[2] == "":
                    continue  # a scan with no people
                try:
                    x, y = float(cells[1]), float(cells[2])
                    if not (math.isfinite(x) and math.isfinite(y)):
                        raise ValueError
                except ValueError:
                    raise UserError(f"{p}:{n}: x_m,y_m {cells[1]!r},{cells[2]!r} are not two numbers "
                                    "(leave both empty for a scan without people)") from None
                legs.append((x, y))
    except UnicodeDecodeError:
        raise UserError(f"{p}: not a text CSV file") from None
    except OSError as e:
        raise UserError(f"{p}: unreadable: {e.strerror or e}") from None
    return out


def read_capture_labels(capture: str | Path, sensor: str, labels_csv: str | Path, tol_ms: float = 50.0) -> list[LabelledScan]:
    """The scans of `sensor` in a capture that the labels CSV speaks of (see the module docstring).

    Each label time goes to the nearest scan within `tol_ms`; a label time with no scan
    that near raises UserError naming the CSV. Every segment of such a scan that is not
    near a label is a negative: the CSV is taken to label every leg of the scans it names."""
    from .capture import CaptureError, read_sensor_scans

    labels = read_labels_csv(labels_csv)
    cp = Path(capture)
    if not cp.exists():
        raise SourceError(f"{cp}: file not found")
    try:
        recs = [s for s in read_sensor_scans(cp, sensor) if isinstance(s, Scan)]
    except CaptureError as e:
        raise SourceError(str(e)) from None
    if not recs:
        raise SourceError(f"{cp}: no scans of sensor {sensor!r} (its channel ends in /{sensor}/scan)")
    recs.sort(key=lambda s: s.stamp_ns)
    stamps_ms = np.array([s.stamp_ns for s in recs], dtype=np.float64) / 1e6
    label = f"{cp}:{sensor}"
    every = [LabelledScan(s.ranges, _angles(s), s.stamp_ns, None, None, 0.0, label, s.line) for s in recs]
    _with_prev(every)
    chosen: dict[int, list[tuple[float, float]]] = {}
    for t, legs in sorted(labels.items()):
        i = int(np.searchsorted(stamps_ms, t))
        near = [j for j in (i - 1, i) if 0 <= j < len(recs)]
        j = min(near, key=lambda j: abs(stamps_ms[j] - t))
        if abs(stamps_ms[j] - t) > tol_ms:
            raise UserError(f"{labels_csv}: t_ms {t:g} has no scan of sensor {sensor!r} within {tol_ms:g} ms "
                            f"(the capture's scans span {stamps_ms[0]:.0f}..{stamps_ms[-1]:.0f} ms)")
        chosen.setdefault(j, []).extend(legs)
    out = []
    for j, legs in sorted(chosen.items()):
        s = every[j]
        s.legs = np.array(legs, dtype=np.float64).reshape(-1, 2)
        s.labelled_all = True
        out.append(s)
    return out
