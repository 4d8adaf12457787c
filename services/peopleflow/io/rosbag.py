"""ROS 1 `.bag` and ROS 2 bag folders (sqlite3 or mcap), through the `rosbags` package.

- `read_rosbag(path, topic, odom_topic=None)`: sensor_msgs/LaserScan -> Scan,
  nav_msgs/Odometry -> Odom, time-ordered by HEADER stamp (not record time).
  Ranges that are not finite, <= 0, below range_min or above range_max -> NaN.
- `read_transforms(path)`: /tf_static and /tf -> (stamp_ns, Transform, static).
- `laser_static_pose(path, laser_frame, base_frame)`: the chain of static
  transforms base_frame -> laser_frame, composed in 2D.
- `list_topics(path)`: (topic, type, count) for `peopleflow inspect`.
Frame names lose a leading '/', so '/base_link' and 'base_link' are one frame.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .records import Odom, ReadStats, Scan, Transform
from .textlog import Report, ScanGate

LASERSCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf_static", "/tf")
# Header stamps may disagree slightly with record order (several publishers, one
# bag): records are re-sorted within this window of header time before the
# gate, so only truly late scans are skipped as "backwards".
REORDER_WINDOW_NS = 1_000_000_000
# A /tf transform whose value never changes more than this is a static mount
STATIC_TOL = 1e-6


class BagError(ValueError):
    """A bag that cannot be used as asked (no such topic, wrong type); str() is one line."""


def _reader(path: str | Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: file not found")
    # ROS 1 bags carry their message definitions; ROS 2 bags may not, so give a default store
    return AnyReader([p], default_typestore=get_typestore(Stores.LATEST))


def norm_topic(topic: str) -> str:
    return topic.lstrip("/")


def frame_name(name: str) -> str:
    return name.lstrip("/")


def list_topics(path: str | Path) -> list[tuple[str, str, int]]:
    """(topic, message type, message count) per topic, in the bag's order (ROS 2 type names)."""
    out: dict[tuple[str, str], int] = {}
    with _reader(path) as r:
        for c in r.connections:
            key = (c.topic, c.msgtype)
            out[key] = out.get(key, 0) + int(c.msgcount)
    return [(t, ty, n) for (t, ty), n in out.items()]


def laserscan_topics(path: str | Path) -> list[str]:
    return [t for t, ty, _ in list_topics(path) if ty == LASERSCAN]


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def scan_from_msg(msg: Any, index: int) -> Scan:
    """A deserialized LaserScan -> Scan. Raises ValueError when it cannot be a scan."""
    ranges = np.asarray(msg.ranges, dtype=np.float32).copy()
    if ranges.size == 0:
        raise ValueError("empty ranges")
    a_min, a_inc = float(msg.angle_min), float(msg.angle_increment)
    if not (math.isfinite(a_min) and math.isfinite(a_inc)) or a_inc == 0.0:
        raise ValueError(f"bad angles (angle_min {a_min}, angle_increment {a_inc})")
    r_min, r_max = float(msg.range_min), float(msg.range_max)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(ranges) | (ranges <= 0.0)
        if math.isfinite(r_min):
            bad |= ranges < r_min
        if math.isfinite(r_max) and r_max > 0.0:
            bad |= ranges > r_max
    ranges[bad] = np.nan
    inten = None
    if len(msg.intensities) == len(ranges):
        inten = np.asarray(msg.intensities, dtype=np.float32).copy()
    return Scan(
        stamp_ns=_stamp_ns(msg.header),
        angle_min=a_min,
        angle_increment=a_inc,
        ranges=ranges,
        range_max=r_max,
        range_min=r_min,
        intensities=inten,
        line=index,
    )


def odom_from_msg(msg: Any) -> Odom:
    p = msg.pose.pose
    return Odom(
        stamp_ns=_stamp_ns(msg.header),
        x=float(p.position.x),
        y=float(p.position.y),
        yaw=_yaw(p.orientation),
        vx=float(msg.twist.twist.linear.x),
        wz=float(msg.twist.twist.angular.z),
        frame=frame_name(msg.header.frame_id) or "odom",
        child_frame=frame_name(msg.child_frame_id) or "base_link",
    )


def _find(conns: list, topic: str, msgtype: str, path: Path, what: str) -> list:
    want = norm_topic(topic)
    found = [c for c in conns if norm_topic(c.topic) == want]
    if not found:
        have = ", ".join(sorted({c.topic for c in conns if c.msgtype == msgtype})) or "none"
        raise BagError(f"{path}: no {what} topic {topic!r} (topics of type {msgtype}: {have})")
    wrong = [c for c in found if c.msgtype != msgtype]
    if wrong:
        raise BagError(f"{path}: topic {topic!r} is {wrong[0].msgtype}, expected {msgtype}")
    return found


def read_rosbag(
    path: str | Path,
    topic: str,
    odom_topic: str | None = None,
    report: Report | None = None,
    stats: ReadStats | None = None,
    label: str | None = None,
) -> Iterator[Scan | Odom]:
    """Scans of `topic` (and Odom of `odom_topic`), ordered by header stamp.

    Raises BagError (a ValueError) before yielding when a topic is missing or of
    the wrong type. A message that fails to decode or is not a usable scan is
    skipped, counted as bad and reported as `<path>:<message index>: <what>`.
    """
    p = Path(path)
    gate = ScanGate(label if label is not None else str(path), report, stats, reorder_ns=REORDER_WINDOW_NS)
    st = gate.stats
    with _reader(p) as r:
        conns = list(r.connections)
        scan_conns = _find(conns, topic, LASERSCAN, p, "LaserScan")
        odom_conns = _find(conns, odom_topic, ODOMETRY, p, "Odometry") if odom_topic else []
        scan_ids = {id(c) for c in scan_conns}
        index = 0
        for conn, _t, raw in r.messages(connections=scan_conns + odom_conns):
            is_scan = id(conn) in scan_ids
            if is_scan:
                index += 1
                st.lines += 1
            try:
                msg = r.deserialize(raw, conn.msgtype)
                rec: Scan | Odom = scan_from_msg(msg, index) if is_scan else odom_from_msg(msg)
            except Exception as e:  # noqa: BLE001 - any decoder failure is one bad message
                if is_scan:
                    gate.bad(index, f"cannot read {conn.topic} message: {e}")
                continue
            yield from gate.push(rec)
        yield from gate.drain()


def read_transforms(path: str | Path) -> Iterator[tuple[int, Transform, bool]]:
    """Every transform of /tf_static and /tf as (header stamp ns, Transform, from_tf_static)."""
    with _reader(path) as r:
        conns = [c for c in r.connections if c.topic in TF_TOPICS and c.msgtype == TFMESSAGE]
        if not conns:  # messages(connections=[]) would mean every message of the bag
            return
        for conn, _t, raw in r.messages(connections=conns):
            try:
                msg = r.deserialize(raw, conn.msgtype)
            except Exception:  # noqa: BLE001 - a damaged tf message only loses that message
                continue
            for tr in msg.transforms:
                t = tr.transform
                yield (
                    _stamp_ns(tr.header),
                    Transform(
                        parent=frame_name(tr.header.frame_id),
                        child=frame_name(tr.child_frame_id),
                        x=float(t.translation.x),
                        y=float(t.translation.y),
                        yaw=_yaw(t.rotation),
                    ),
                    conn.topic == "/tf_static",
                )


def static_transforms(path: str | Path) -> dict[tuple[str, str], Transform]:
    """parent/child pairs that never move: all of /tf_static, plus /tf pairs constant over the bag."""
    static: dict[tuple[str, str], Transform] = {}
    first: dict[tuple[str, str], Transform] = {}
    moving: set[tuple[str, str]] = set()
    for _stamp, tr, is_static in read_transforms(path):
        key = (tr.parent, tr.child)
        if is_static:
            static[key] = tr
            continue
        f = first.setdefault(key, tr)
        if (
            abs(f.x - tr.x) > STATIC_TOL
            or abs(f.y - tr.y) > STATIC_TOL
            or abs(math.remainder(f.yaw - tr.yaw, math.tau)) > STATIC_TOL
        ):
            moving.add(key)
    for key, tr in first.items():
        if key not in moving and key not in static:
            static[key] = tr
    return static


def compose(a: Transform, b: Transform) -> Transform:
    """a: P -> Q, b: Q -> R  =>  P -> R."""
    c, s = math.cos(a.yaw), math.sin(a.yaw)
    return Transform(
        parent=a.parent,
        child=b.child,
        x=a.x + c * b.x - s * b.y,
        y=a.y + s * b.x + c * b.y,
        yaw=math.remainder(a.yaw + b.yaw, math.tau),
    )


def invert(a: Transform) -> Transform:
    c, s = math.cos(a.yaw), math.sin(a.yaw)
    return Transform(parent=a.child, child=a.parent, x=-(c * a.x + s * a.y), y=-(-s * a.x + c * a.y), yaw=-a.yaw)


def chain(transforms: dict[tuple[str, str], Transform], parent: str, child: str) -> Transform | None:
    """parent -> child through the transform tree (edges usable both ways), or None."""
    parent, child = frame_name(parent), frame_name(child)
    if parent == child:
        return Transform(parent, child, 0.0, 0.0, 0.0)
    edges: dict[str, list[Transform]] = {}
    for tr in transforms.values():
        edges.setdefault(tr.parent, []).append(tr)
        edges.setdefault(tr.child, []).append(invert(tr))
    # breadth-first: the tf tree is small
    todo = [Transform(parent, parent, 0.0, 0.0, 0.0)]
    seen = {parent}
    while todo:
        cur = todo.pop(0)
        for e in edges.get(cur.child, []):
            if e.child in seen:
                continue
            nxt = compose(cur, e)
            if nxt.child == child:
                return nxt
            seen.add(nxt.child)
            todo.append(nxt)
    return None


def laser_frame(path: str | Path, topic: str) -> str | None:
    """The frame_id of the first scan of `topic`."""
    with _reader(path) as r:
        conns = _find(list(r.connections), topic, LASERSCAN, Path(path), "LaserScan")
        for conn, _t, raw in r.messages(connections=conns):
            try:
                return frame_name(r.deserialize(raw, conn.msgtype).header.frame_id)
            except Exception:  # noqa: BLE001
                continue
    return None


def laser_static_pose(path: str | Path, topic: str, base_frame: str = "base_link") -> Transform | None:
    """The laser's pose in `base_frame` from the bag's static transforms, or None when unknown."""
    frame = laser_frame(path, topic)
    if not frame:
        return None
    return chain(static_transforms(path), base_frame, frame)
