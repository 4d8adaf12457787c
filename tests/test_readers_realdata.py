"""Readers on the real recordings in ../shared/data (skipped when the folder is absent)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from peopleflow.io import carmen, rosbag, sources
from peopleflow.io.records import Odom, ReadStats, Scan

pytestmark = pytest.mark.realdata


def read(path: Path, topic: str | None = None, odom_topic: str | None = None):
    stats = ReadStats()
    reports: list[str] = []
    if topic is not None:
        recs = list(rosbag.read_rosbag(path, topic, odom_topic, report=reports.append, stats=stats))
    else:
        recs = list(sources.read_log(path, report=reports.append, stats=stats))
    scans = [r for r in recs if isinstance(r, Scan)]
    odoms = [r for r in recs if isinstance(r, Odom)]
    stamps = [r.stamp_ns for r in recs]
    assert stamps == sorted(stamps), "records must come out time-ordered"
    assert stats.scans == len(scans)
    return scans, odoms, stats, reports


def header_stamps(path: Path, topic: str) -> list[int]:
    """The header stamps straight from rosbags, to check ours against."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        out = []
        for c, _t, raw in r.messages(connections=conns):
            h = r.deserialize(raw, c.msgtype).header
            out.append(h.stamp.sec * 1_000_000_000 + h.stamp.nanosec)
    return out


def mean_interval_ms(stats: ReadStats) -> float:
    return (stats.last_ns - stats.first_ns) / 1e6 / (stats.scans - 1)


def test_leg_tracker_demo_bag(shared_data: Path) -> None:
    path = shared_data / "leg_tracker" / "demo_stationary_simple_environment.bag"
    assert rosbag.laserscan_topics(path) == ["/scan"]
    scans, odoms, stats, reports = read(path)
    assert len(scans) == 1265 and not odoms and reports == []
    assert {len(s.ranges) for s in scans} == {512} and stats.beams == 512
    assert 95.0 < mean_interval_ms(stats) < 105.0  # ~10 Hz
    s = scans[0]
    assert math.isclose(s.angle_min, -math.pi / 2, abs_tol=1e-6)
    last = s.angle_min + 511 * s.angle_increment
    assert math.isclose(last, math.pi / 2 - s.angle_increment, abs_tol=1e-3)
    assert math.isclose(s.range_max, 5.6, abs_tol=1e-6)
    # header stamps, not record times
    assert [x.stamp_ns for x in scans] == sorted(header_stamps(path, "/scan"))
    # readings beyond range_max are no-returns; the rest lie inside the limits
    finite = np.concatenate([x.ranges[np.isfinite(x.ranges)] for x in scans[:50]])
    assert finite.min() >= s.range_min and finite.max() <= s.range_max
    assert np.isnan(s.ranges).any() and np.isfinite(s.ranges).sum() > 100


@pytest.mark.parametrize("n, topic", [(1, "right_scan"), (2, "right_scan"), (7, "/rear_scan")])
def test_leg_tracker_positive_raw(shared_data: Path, n: int, topic: str) -> None:
    path = shared_data / "leg_tracker" / f"positive_{n}_raw.bag"
    (listed,) = [(t, c) for t, ty, c in rosbag.list_topics(path) if ty == rosbag.LASERSCAN]
    assert listed[0] == topic
    scans, _, stats, reports = read(path)
    assert len(scans) == listed[1] and 243 <= len(scans) <= 510 and reports == []
    assert stats.beams == 768 and {len(s.ranges) for s in scans} == {768}
    s = scans[0]
    assert math.isclose(math.degrees(s.angle_min), -135.0, abs_tol=1e-3)
    assert math.isclose(math.degrees(s.angle_min + 768 * s.angle_increment), 135.0, abs_tol=1e-3)
    assert 125.0 < mean_interval_ms(stats) < 142.0  # ~7.5 Hz


def test_leg_tracker_negative_2_three_lasers(shared_data: Path) -> None:
    path = shared_data / "leg_tracker" / "negative_2.bag"
    assert sorted(rosbag.laserscan_topics(path)) == ["/left_scan", "/rear_scan", "/right_scan"]
    counts = {}
    firsts = {}
    for topic in ("/left_scan", "/right_scan", "/rear_scan"):
        scans, _, stats, reports = read(path, topic)
        assert reports == [] and stats.beams == 768
        counts[topic] = len(scans)
        firsts[topic] = scans[0].stamp_ns
        assert 125.0 < mean_interval_ms(stats) < 142.0
    # the README says 435 each; the bag itself holds one /right_scan fewer
    assert counts == {"/left_scan": 435, "/right_scan": 434, "/rear_scan": 435}
    # recorded together: their first stamps lie within one scan period
    assert max(firsts.values()) - min(firsts.values()) < 150_000_000
    # no tf in this bag: the mounting is not known from the data
    assert rosbag.laser_static_pose(path, "/left_scan") is None


def test_sick_lms1xx_bag(shared_data: Path) -> None:
    path = shared_data / "sick" / "rms_1xxx_lms_1xx_movement_off.bag"
    assert rosbag.laserscan_topics(path) == ["/sick_lms_1xx/scan"]
    scans, _, stats, reports = read(path)
    assert len(scans) == 89 and stats.beams == 541 and reports == []
    s = scans[0]
    assert math.isclose(math.degrees(s.angle_min), -135.0, abs_tol=1e-3)
    assert math.isclose(math.degrees(s.angle_min + 540 * s.angle_increment), 135.0, abs_tol=1e-3)
    assert 18.0 < mean_interval_ms(stats) < 22.0  # 50 Hz
    assert s.intensities is not None and len(s.intensities) == 541
    # /tf holds cloud -> radar, constant over the bag
    static = rosbag.static_transforms(path)
    assert ("cloud", "radar") in static


def test_carmen_intel(shared_data: Path) -> None:
    scans, odoms, stats, reports = read(shared_data / "carmen" / "intel-corrected.log.gz")
    assert len(scans) == 910 and len(odoms) == 910 and stats.beams == 180 and stats.bad == 0
    # IPC stamps jitter: a few records come stamped before their predecessor, and are reordered
    assert stats.backwards == len(reports) and all(r.endswith("scan reordered") for r in reports)
    s = scans[0]
    assert math.isclose(s.angle_min, -math.pi / 2) and math.isclose(s.angle_increment, math.radians(1.0))
    # SICK LMS2xx no-returns (81.83 m) are NaN; what is left is a building's scale
    vals = np.concatenate([x.ranges for x in scans])
    assert np.isnan(vals).any() and np.nanmax(vals) < 80.0 and np.nanmin(vals) > 0.0
    # robot poses: a continuous path, metres between consecutive scans at most
    xy = np.array([(o.x, o.y) for o in odoms])
    steps = np.hypot(*np.diff(xy, axis=0).T)
    assert steps.max() < 3.0 and np.ptp(xy[:, 0]) > 5.0


def test_carmen_aces(shared_data: Path) -> None:
    scans, odoms, stats, _ = read(shared_data / "carmen" / "aces-corrected.log.gz")
    assert len(scans) == 440 and len(odoms) == 440 and stats.beams == 180 and stats.bad == 0


def test_carmen_freiburg(shared_data: Path) -> None:
    scans, _, stats, _ = read(shared_data / "carmen" / "freiburg-079-corrected.log.gz")
    assert len(scans) == 4791 and stats.beams == 360 and stats.bad == 0
    assert math.isclose(scans[0].angle_increment, math.radians(0.5))
    # PARAM robot_front_laser_max 80.99: the 81.91 no-returns are NaN
    assert scans[0].range_max == pytest.approx(80.99)


def test_carmen_killian_robotlaser(shared_data: Path) -> None:
    path = shared_data / "carmen" / "killian.g2o.zip"
    scans, odoms, stats, reports = read(path)
    assert len(scans) == 3873 and len(odoms) == 3873 and stats.beams == 180 and reports == []
    s = scans[0]
    assert math.isclose(s.angle_min, -1.570796) and math.isclose(s.angle_increment, 0.017453)
    assert s.range_max == 50.0
    assert scans[0].stamp_ns == 1031745824_658000000  # the record's timestamp field, exact
    pose = carmen.carmen_static_pose(path)
    assert pose is not None and abs(pose.x) < 1.0 and abs(pose.y) < 1.0
