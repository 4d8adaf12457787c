"""Log readers on small files written here: both forms of each text format, both
timestamp forms, damaged copies (exact report lines), CARMEN, ROS 1 / ROS 2 bags."""

from __future__ import annotations

import datetime as dt
import gzip
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from peopleflow.config import parse_site
from peopleflow.io import carmen, rosbag, sources
from peopleflow.io.hokuyo_text import read_hokuyo_text
from peopleflow.io.records import Odom, ReadStats, Scan
from peopleflow.io.sick_csv import read_sick_csv
from peopleflow.io.timestamps import parse_stamp_ns, seconds_to_ns

MS = 1_000_000


def utc_ns(*args: int, us: int = 0, tz: dt.tzinfo = dt.UTC) -> int:
    t = dt.datetime(*args, us, tzinfo=tz)
    return (int(t.timestamp()) * 1_000_000 + us) * 1000


# ---------------------------------------------------------------- time stamps


@pytest.mark.parametrize(
    "text, expected",
    [
        ("1375192800041", 1375192800041 * MS),
        ("2013-07-30T14:00:00.041", utc_ns(2013, 7, 30, 14, 0, 0, us=41_000)),
        ("2013-07-30 14:00:00.041", utc_ns(2013, 7, 30, 14, 0, 0, us=41_000)),
        ("2013-07-30T14:00:00.041Z", utc_ns(2013, 7, 30, 14, 0, 0, us=41_000)),
        ("2013-07-30T16:00:00.041+02:00", utc_ns(2013, 7, 30, 14, 0, 0, us=41_000)),
        ("2013-07-30T08:30:00.041-0530", utc_ns(2013, 7, 30, 14, 0, 0, us=41_000)),
        ("2013-07-30T14:00:00", utc_ns(2013, 7, 30, 14, 0, 0)),
        ("2013-07-30T14:00:00.041250", utc_ns(2013, 7, 30, 14, 0, 0, us=41_250)),
        ("2013-12-31T23:59:59.999Z", utc_ns(2013, 12, 31, 23, 59, 59, us=999_000)),
        ("2024-02-29T00:00:00.000", utc_ns(2024, 2, 29, 0, 0, 0)),
    ],
)
def test_timestamp_forms(text: str, expected: int) -> None:
    assert parse_stamp_ns(text) == expected


def test_contract_example_pair_is_one_instant() -> None:
    assert parse_stamp_ns("1375192800041") == parse_stamp_ns("2013-07-30T14:00:00.041")


@pytest.mark.parametrize(
    "text",
    ["", "abc", "13751928OOO41", "2013-13-01T00:00:00.000", "2013-07-30T24:00:00.000", "2013-07-30T14:61:00",
     "2013-07-30X14:00:00", "2013-07-30T14:00:00.041+2", "2013-07-30T14:00:00.", "2013-02-30T00:00:00", "nan"],
)
def test_bad_timestamps_raise(text: str) -> None:
    with pytest.raises(ValueError):
        parse_stamp_ns(text)


def test_seconds_to_ns_is_exact_for_decimal_text() -> None:
    assert seconds_to_ns("1031745824.658000") == 1031745824_658000000
    assert seconds_to_ns("0.000246") == 246_000
    with pytest.raises(ValueError):
        seconds_to_ns("nan")


# ---------------------------------------------------------------- SICK CSV


def sick_line(stamp: str, mm: list[int], raw: bool, header_value: str = "7") -> str:
    head = [header_value] * 21 if raw else []
    return ";".join([stamp, *head, *map(str, mm)])


def test_sick_both_forms_and_stamps(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    a = rng.integers(1, 20000, 1081)
    b = rng.integers(1, 20000, 1081)
    a[[0, 500, 1080]] = 0
    p = tmp_path / "SICK.csv"
    p.write_text(
        sick_line("1375192800041", list(a), raw=True) + "\n"
        + sick_line("2013-07-30 14:00:00.061", list(b), raw=False) + "\n"
    )
    stats = ReadStats()
    scans = list(read_sick_csv(p, stats=stats))
    assert [s.stamp_ns for s in scans] == [1375192800041 * MS, 1375192800061 * MS]
    assert [s.line for s in scans] == [1, 2]
    s0 = scans[0]
    assert s0.ranges.dtype == np.float32 and len(s0.ranges) == 1081
    assert math.isclose(s0.angle_min, math.radians(-135)) and math.isclose(s0.angle_increment, math.radians(0.25))
    assert np.isnan(s0.ranges[[0, 500, 1080]]).all()
    good = a != 0
    np.testing.assert_allclose(s0.ranges[good], a[good] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(scans[1].ranges, b / 1000.0, rtol=1e-6)
    assert (stats.scans, stats.bad, stats.beams) == (2, 0, 1081)


def test_sick_readings_are_the_last_fields(tmp_path: Path) -> None:
    # raw header values that look like ranges must not leak into the readings
    p = tmp_path / "s.csv"
    p.write_text(sick_line("1000", [1000, 2000, 3000], raw=True, header_value="9999") + ";\n")
    (scan,) = read_sick_csv(p, beams=3)
    np.testing.assert_allclose(scan.ranges, [1.0, 2.0, 3.0])


def test_sick_damaged_copy_reports_exact_lines(tmp_path: Path) -> None:
    full = list(range(1, 1082))
    lines = [
        sick_line("1000", full, raw=True),                       # 1 good
        sick_line("1020", full, raw=True)[:4001],                # 2 truncated
        "",                                                      # 3 empty
        sick_line("1040", full, raw=True),                       # 4 good
        sick_line("1040", full, raw=True),                       # 5 exact duplicate
        sick_line("1060", full[:-126], raw=True),                # 6 wrong count: 977 fields
        sick_line("1080", full[:10] + ["abc"] + full[11:], raw=True),  # 7 text in a field
        sick_line("1100", full[:20] + ["NaN"] + full[21:], raw=True),  # 8 NaN
        sick_line("1030", full, raw=True),                       # 9 backwards
        sick_line("xx:yy", full, raw=True),                      # 10 bad stamp
        "   ",                                                   # 11 blank
        sick_line("1120", full, raw=False),                      # 12 good (other form)
        sick_line("1140", [5] * 1081, raw=True),                 # 13 good
    ]
    p = tmp_path / "SICK.csv"
    p.write_text("\n".join(lines))  # no newline after the last line
    reports: list[str] = []
    stats = ReadStats()
    scans = list(read_sick_csv(p, report=reports.append, stats=stats))
    truncated_fields = lines[1].count(";") + 1
    assert reports == [
        f"{p}:2: expected 1103 fields, got {truncated_fields}",
        f"{p}:5: duplicate of line 4; scan skipped",
        f"{p}:6: expected 1103 fields, got 977",
        f"{p}:7: field 33 is not an integer: 'abc'",
        f"{p}:8: NaN in field 43",
        f"{p}:9: time stamp goes backwards by 10.000 ms (line 4); scan skipped",
        f"{p}:10: bad time stamp 'xx:yy'",
    ]
    assert [s.line for s in scans] == [1, 4, 12, 13]
    assert [s.stamp_ns // MS for s in scans] == [1000, 1040, 1120, 1140]
    np.testing.assert_allclose(scans[0].ranges, np.arange(1, 1082) / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(scans[3].ranges, 0.005)
    assert (stats.lines, stats.scans, stats.bad, stats.empty, stats.duplicates, stats.backwards) == (13, 4, 5, 2, 1, 1)
    assert stats.problems == reports
    assert (stats.first_ns, stats.last_ns) == (1000 * MS, 1140 * MS)


def test_sick_expected_count_follows_the_file_form(tmp_path: Path) -> None:
    p = tmp_path / "pre.csv"
    p.write_text("1;1;2;3\n2;1;2\n")
    reports: list[str] = []
    list(read_sick_csv(p, beams=3, report=reports.append))
    assert reports == [f"{p}:2: expected 4 fields, got 3"]
    q = tmp_path / "first_bad.csv"
    q.write_text("2;1;2\n")
    reports.clear()
    list(read_sick_csv(q, beams=3, report=reports.append))
    assert reports == [f"{q}:1: expected 25 or 4 fields, got 3"]


def test_sick_header_line_skipped_and_negative_reported(tmp_path: Path) -> None:
    p = tmp_path / "h.csv"
    p.write_text("TIMESTAMP;R1;R2;R3\n1;1;2;3\n2;1;-2;3\n")
    reports: list[str] = []
    scans = list(read_sick_csv(p, beams=3, report=reports.append))
    assert [s.line for s in scans] == [2]
    assert reports == [f"{p}:3: negative range in field 3: -2"]


def test_sick_gzip_and_crlf(tmp_path: Path) -> None:
    p = tmp_path / "s.csv.gz"
    with gzip.open(p, "wt", newline="") as f:
        f.write("1;0;2000;3\r\n2;4;5;6\r\n")
    scans = list(read_sick_csv(p, beams=3))
    assert len(scans) == 2 and np.isnan(scans[0].ranges[0]) and scans[0].ranges[1] == np.float32(2.0)


# ---------------------------------------------------------------- Hokuyo text


def test_hokuyo_both_forms(tmp_path: Path) -> None:
    mm = np.arange(721) * 10 + 5  # 5, 15 (error codes < 20 mm) then real ranges
    raw = "time 2013-07-30T14:00:00.041 " + " ".join(f"{v / 1000:.3f}" for v in mm)
    pre = "1375192800066 " + " ".join(str(v) for v in mm)
    p = tmp_path / "HOK.txt"
    p.write_text(raw + "\n" + pre + "\n")
    stats = ReadStats()
    scans = list(read_hokuyo_text(p, stats=stats))
    assert [s.stamp_ns for s in scans] == [1375192800041 * MS, 1375192800066 * MS]
    for s in scans:
        assert s.ranges.dtype == np.float32 and len(s.ranges) == 721
        assert np.isnan(s.ranges[:2]).all()
        np.testing.assert_allclose(s.ranges[2:], mm[2:] / 1000.0, rtol=1e-6)
        assert math.isclose(s.angle_min, math.radians(-90)) and math.isclose(s.angle_increment, math.radians(0.25))
    assert stats.bad == 0 and stats.beams == 721


def test_hokuyo_space_separated_date_time_and_quoted_sick_stamp(tmp_path: Path) -> None:
    p = tmp_path / "h.txt"
    p.write_text("2013-07-30 14:00:00.041 1000 2000 3000\n")
    (scan,) = read_hokuyo_text(p, beams=3)
    assert scan.stamp_ns == 1375192800041 * MS and scan.ranges[2] == np.float32(3.0)
    q = tmp_path / "s.csv"
    q.write_text('"2013-07-30 14:00:00.041";1;2;3\n')
    (scan,) = read_sick_csv(q, beams=3)
    assert scan.stamp_ns == 1375192800041 * MS


def test_hokuyo_units_forced(tmp_path: Path) -> None:
    p = tmp_path / "h.txt"
    p.write_text("1000 1.5 2.5 0.01\ntime 1001 1500 2500 3\n")
    forced_m = [s.ranges.tolist() for s in read_hokuyo_text(p, beams=3, units="m")]
    assert forced_m[0][:2] == [1.5, 2.5] and math.isnan(forced_m[0][2])  # 0.01 m: an error code
    assert forced_m[1] == [1500.0, 2500.0, 3.0]
    reports: list[str] = []
    scans = list(read_hokuyo_text(p, beams=3, units="mm", report=reports.append))
    assert [s.line for s in scans] == [2]
    np.testing.assert_allclose(scans[0].ranges[:2], [1.5, 2.5])
    assert np.isnan(scans[0].ranges[2])
    assert reports == [f"{p}:1: field 2 is not an integer (millimetres): '1.5'"]


def test_hokuyo_damaged_copy_reports_exact_lines(tmp_path: Path) -> None:
    lines = [
        "time 1000 1.0 2.0 3.0",     # 1 good (raw, metres)
        "time 1010 1.0 nan 3.0",     # 2 NaN
        "1020 1000 2000",            # 3 wrong count (truncated)
        "",                          # 4 empty
        "1030 1000 x 3000",          # 5 text in a field
        "1040 1000 2000 0",          # 6 good (pre, mm; 0 -> NaN)
        "1040 1000 2000 0",          # 7 duplicate
        "1035 1000 2000 3000",       # 8 backwards
        "time 1050 1.0 2.0 3.0 4.0",  # 9 wrong count
        "time 10x0 1.0 2.0 3.0",     # 10 bad stamp
        "time 1060 1.0 inf 3.0",     # 11 infinite
        "2013-07-30T14:00:00.041Z 1 2 3000",  # 12 good, ISO stamp
        "time",                      # 13 truncated to nothing
    ]
    p = tmp_path / "HOK.txt"
    p.write_text("\n".join(lines) + "\n")
    reports: list[str] = []
    stats = ReadStats()
    scans = list(read_hokuyo_text(p, beams=3, report=reports.append, stats=stats))
    assert reports == [
        f"{p}:2: NaN in field 4",
        f"{p}:3: expected 4 fields, got 3",
        f"{p}:5: field 3 is not an integer (millimetres): 'x'",
        f"{p}:7: duplicate of line 6; scan skipped",
        f"{p}:8: time stamp goes backwards by 5.000 ms (line 6); scan skipped",
        f"{p}:9: expected 5 fields, got 6",
        f"{p}:10: bad time stamp '10x0'",
        f"{p}:11: infinite value in field 4",
        f"{p}:13: expected 4 fields, got 1",
    ]
    assert [s.line for s in scans] == [1, 6, 12]
    np.testing.assert_allclose(scans[0].ranges, [1.0, 2.0, 3.0])
    assert np.isnan(scans[1].ranges[2]) and scans[1].ranges[0] == np.float32(1.0)
    assert np.isnan(scans[2].ranges[:2]).all() and scans[2].ranges[2] == np.float32(3.0)
    assert (stats.bad, stats.empty, stats.duplicates, stats.backwards, stats.scans) == (7, 1, 1, 1, 3)


# ---------------------------------------------------------------- CARMEN


def flaser(n: int, ranges: list[float], pose: tuple[float, float, float], t: str) -> str:
    x, y, th = pose
    return f"FLASER {n} {' '.join(map(str, ranges))} {x} {y} {th} {x} {y} {th} {t} host {t}"


def robotlaser(ranges: list[float], laser: tuple, robot: tuple, t: str, rem: list[float] = ()) -> str:
    return (
        f"ROBOTLASER1 0 -1.570796 3.141593 0.017453 50.0 0.1 0 {len(ranges)} {' '.join(map(str, ranges))} "
        f"{len(rem)} {' '.join(map(str, rem))} {' '.join(map(str, laser))} {' '.join(map(str, robot))} "
        f"0 0 0 0 0 {t} iB21 {t}"
    )


def test_carmen_flaser_gz(tmp_path: Path) -> None:
    text = "\n".join([
        "# message formats defined: PARAM SYNC ODOM FLASER",
        "PARAM robot_frontlaser_offset 0.0 nohost 0",
        "ODOM 0 0 0 0 0 0 0.1 pippo 0.1",
        flaser(4, [1.0, 81.83, 0, 2.5], (1.0, 2.0, 0.5), "10.25"),
        "NEFF 15",
        flaser(4, [1.0, 1.0, 1.0], (1.0, 2.0, 0.5), "10.3"),  # 3 readings for n = 4
        flaser(4, [1.0, 1.5, 2.0, 2.5], (1.5, 2.0, 0.6), "10.5"),
        flaser(4, [1.0, 1.5, 2.0, 2.0], (1.4, 2.0, 0.6), "10.45"),  # jittered stamp: reordered
        flaser(4, [1.0, 1.5, 2.0, 2.5], (1.6, 2.1, 0.7), "11.0"),
    ]) + "\n"
    p = tmp_path / "intel.log.gz"
    with gzip.open(p, "wt") as f:
        f.write(text)
    reports: list[str] = []
    stats = ReadStats()
    recs = list(sources.read_log(p, report=reports.append, stats=stats))
    assert [type(r).__name__ for r in recs] == ["Odom", "Scan"] * 4
    scans = [r for r in recs if isinstance(r, Scan)]
    odoms = [r for r in recs if isinstance(r, Odom)]
    assert [s.stamp_ns for s in scans] == [10_250_000_000, 10_450_000_000, 10_500_000_000, 11_000_000_000]
    assert [s.line for s in scans] == [4, 8, 7, 9]
    assert [o.stamp_ns for o in odoms] == [s.stamp_ns for s in scans]
    assert (odoms[0].x, odoms[0].y, odoms[0].yaw) == (1.0, 2.0, 0.5)
    assert odoms[1].x == 1.4  # the reordered record keeps its own pose
    s = scans[0]
    assert math.isclose(s.angle_min, -math.pi / 2) and math.isclose(s.angle_increment, math.pi / 4)
    assert s.ranges[0] == np.float32(1.0) and np.isnan(s.ranges[1:3]).all() and s.ranges[3] == np.float32(2.5)
    assert reports == [
        f"{p}:6: FLASER: expected 15 fields for 4 beams, got 14",
        f"{p}:8: time stamp goes backwards by 50.000 ms (line 7); scan reordered",
    ]
    assert (stats.bad, stats.backwards, stats.scans, stats.beams) == (1, 1, 4, 4)


def test_carmen_robotlaser_zip_and_static_pose(tmp_path: Path) -> None:
    body = "\n".join([
        "VERTEX_SE2 0 0 0 0",
        robotlaser([1.27, 51.07, 2.0], (2.0, 3.0, 0.5), (1.9, 3.0, 0.5), "1031745824.658000", rem=[0.5, 0.6]),
        robotlaser([1.0, 1.0, 1.0], (2.0, 3.0, 0.5), (1.9, 3.0, 0.5), "1031745827.297000"),
        "EDGE_SE2 0 1 0 0 0 1 0 0 1 0 1",
    ]) + "\n"
    p = tmp_path / "killian.g2o.zip"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("killian.g2o", body)
        z.writestr("__MACOSX/._killian.g2o", "junk")
    assert sources.sniff_format(p) == "carmen"
    recs = list(carmen.read_carmen(p))
    scans = [r for r in recs if isinstance(r, Scan)]
    assert [s.stamp_ns for s in scans] == [1031745824_658000000, 1031745827_297000000]
    assert math.isclose(scans[0].angle_min, -1.570796) and math.isclose(scans[0].angle_increment, 0.017453)
    assert scans[0].range_max == 50.0 and np.isnan(scans[0].ranges[1]) and scans[0].ranges[2] == np.float32(2.0)
    odom = next(r for r in recs if isinstance(r, Odom))
    assert (odom.x, odom.y, odom.yaw) == (1.9, 3.0, 0.5)
    tr = carmen.carmen_static_pose(p)
    assert tr is not None and tr.parent == "base_link"
    assert math.isclose(tr.x, 0.1 * math.cos(0.5), abs_tol=1e-9)
    assert math.isclose(tr.y, -0.1 * math.sin(0.5), abs_tol=1e-9)
    assert math.isclose(tr.yaw, 0.0, abs_tol=1e-12)


def test_carmen_zip_with_two_logs_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "two.zip"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("a.log", "FLASER 0 0 0 0 0 0 0 1 h 1\n")
        z.writestr("b.log", "")
    with pytest.raises(ValueError, match="expected one log"):
        list(carmen.read_carmen(p))


# ---------------------------------------------------------------- ROS bags


def _msgs(store):
    from rosbags.typesys import get_types_from_msg, get_typestore

    ts = get_typestore(store)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # the noetic store lacks tf2_msgs
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts, ts.types


def write_bag(
    path: Path, kind: str, scans: list[tuple[int, int, list[float]]], odom: bool = True, tf: bool = True
) -> None:
    """kind: ros1 | sqlite3 | mcap. scans: (record time ns, header stamp ns, ranges)."""
    from rosbags.typesys import Stores

    ros1 = kind == "ros1"
    ts, T = _msgs(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    Time = T["builtin_interfaces/msg/Time"]
    Hdr = T["std_msgs/msg/Header"]

    def header(ns: int, frame: str):
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return Hdr(seq=0, stamp=stamp, frame_id=frame) if ros1 else Hdr(stamp=stamp, frame_id=frame)

    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]

    def q(yaw: float):
        return Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def tf_(parent: str, child: str, x: float, y: float, yaw: float, ns: int):
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(ns, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=V3(x=x, y=y, z=0.3), rotation=q(yaw)),
        )

    msgs = []
    for rec_ns, stamp_ns, ranges in scans:
        m = T["sensor_msgs/msg/LaserScan"](
            header=header(stamp_ns, "/laser"), angle_min=-1.0, angle_max=1.0, angle_increment=0.5,
            time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=10.0,
            ranges=np.array(ranges, dtype=np.float32), intensities=np.array([], dtype=np.float32),
        )
        msgs.append(("/scan", "sensor_msgs/msg/LaserScan", rec_ns, m))
        if odom:
            P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=stamp_ns / 1e9, y=0.0, z=0.0),
                                            orientation=q(0.25))
            o = T["nav_msgs/msg/Odometry"](
                header=header(stamp_ns, "odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=V3(x=0.5, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.1)),
                    covariance=np.zeros(36)),
            )
            msgs.append(("/odom", "nav_msgs/msg/Odometry", rec_ns + 1, o))
    TFM = T["tf2_msgs/msg/TFMessage"]
    t0 = scans[0][0]
    for k in range(3 if tf else 0):  # a constant /tf (static in ROS 1 style) and a moving one
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t0 + k,
                     TFM(transforms=[tf_("/mount", "/laser", 0.0, 0.2, math.pi / 2, t0 + k),
                                     tf_("odom", "base_link", 0.1 * k, 0.0, 0.0, t0 + k)])))
    if tf:
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", t0, TFM(transforms=[tf_("base_link", "mount", 0.5, 0.0, 0.0, t0)])))
    msgs.sort(key=lambda m: m[2])
    if ros1:
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = {}
            for topic, mt, t, m in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mt, typestore=ts)
                w.write(conns[topic], t, ts.serialize_ros1(m, mt))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=8, storage_plugin=plugin) as w:
            conns = {}
            for topic, mt, t, m in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mt, typestore=ts)
                w.write(conns[topic], t, ts.serialize_cdr(m, mt))


BASE = 1_700_000_000_000_000_000


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_rosbag_scans_odom_tf(tmp_path: Path, kind: str) -> None:
    path = tmp_path / ("b.bag" if kind == "ros1" else f"b_{kind}")
    inf = float("inf")
    scans_in = [
        # record time is 40 ms after the header stamp: the header stamp is what counts
        (BASE + 40 * MS, BASE, [1.0, inf, 0.0, 0.05, 12.0]),
        (BASE + 140 * MS, BASE + 100 * MS, [2.0, 2.0, 2.0, 2.0, 2.0]),
        (BASE + 240 * MS, BASE + 200 * MS, [3.0, float("nan"), 10.0, 0.1, 9.5]),
    ]
    write_bag(path, kind, scans_in)
    assert sources.is_rosbag(path)
    topics = {t: (ty, n) for t, ty, n in rosbag.list_topics(path)}
    assert topics["/scan"] == ("sensor_msgs/msg/LaserScan", 3)
    assert topics["/odom"] == ("nav_msgs/msg/Odometry", 3)
    stats = ReadStats()
    recs = list(rosbag.read_rosbag(path, "scan", odom_topic="/odom", stats=stats))
    scans = [r for r in recs if isinstance(r, Scan)]
    odoms = [r for r in recs if isinstance(r, Odom)]
    assert [s.stamp_ns for s in scans] == [BASE, BASE + 100 * MS, BASE + 200 * MS]
    assert [r.stamp_ns for r in recs] == sorted(r.stamp_ns for r in recs)
    s = scans[0]
    assert (s.angle_min, s.angle_increment, s.range_min, s.range_max) == (-1.0, 0.5, pytest.approx(0.1), 10.0)
    assert s.ranges[0] == 1.0 and np.isnan(s.ranges[1:]).all()  # inf, 0, < range_min, > range_max
    np.testing.assert_array_equal(np.isnan(scans[2].ranges), [False, True, False, False, False])
    assert len(odoms) == 3 and math.isclose(odoms[1].yaw, 0.25, abs_tol=1e-6)
    assert (odoms[1].vx, odoms[1].wz, odoms[1].frame, odoms[1].child_frame) == (0.5, 0.1, "odom", "base_link")
    assert (stats.scans, stats.beams, stats.bad) == (3, 5, 0)

    static = rosbag.static_transforms(path)
    assert ("base_link", "mount") in static and ("mount", "laser") in static
    assert ("odom", "base_link") not in static  # it moves
    pose = rosbag.laser_static_pose(path, "/scan", "/base_link")
    assert pose is not None and (pose.parent, pose.child) == ("base_link", "laser")
    assert math.isclose(pose.x, 0.5, abs_tol=1e-9) and math.isclose(pose.y, 0.2, abs_tol=1e-9)
    assert math.isclose(pose.yaw, math.pi / 2, abs_tol=1e-9)


def test_rosbag_reorders_header_jitter_and_reports(tmp_path: Path) -> None:
    path = tmp_path / "j.bag"
    write_bag(path, "ros1", [
        (BASE, BASE + 100 * MS, [1.0] * 5),
        (BASE + 1, BASE + 60 * MS, [2.0] * 5),   # late header stamp, within the window
        (BASE + 2, BASE + 200 * MS, [3.0] * 5),
        (BASE + 3, BASE + 5000 * MS, [4.0] * 5),
        (BASE + 4, BASE + 300 * MS, [5.0] * 5),  # late, but nothing after it went out yet
        (BASE + 5, BASE + 6100 * MS, [6.0] * 5),
        (BASE + 6, BASE + 4000 * MS, [7.0] * 5),  # older than what went out: skipped
    ], odom=False)
    reports: list[str] = []
    stats = ReadStats()
    scans = [r for r in rosbag.read_rosbag(path, "/scan", report=reports.append, stats=stats)]
    assert [(s.stamp_ns - BASE) // MS for s in scans] == [60, 100, 200, 300, 5000, 6100]
    assert [s.ranges[0] for s in scans] == [2.0, 1.0, 3.0, 5.0, 4.0, 6.0]
    assert reports == [
        f"{path}:2: time stamp goes backwards by 40.000 ms (line 1); scan reordered",
        f"{path}:5: time stamp goes backwards by 4700.000 ms (line 4); scan reordered",
        f"{path}:7: time stamp goes backwards by 1000.000 ms (line 4); scan skipped",
    ]
    assert stats.backwards == 3 and stats.scans == 6


def test_rosbag_without_tf_has_no_static_pose(tmp_path: Path) -> None:
    path = tmp_path / "notf.bag"
    write_bag(path, "ros1", [(BASE, BASE, [1.0] * 5)], tf=False)
    assert rosbag.static_transforms(path) == {}
    assert rosbag.laser_static_pose(path, "/scan") is None


def test_rosbag_missing_topic_is_one_line_error(tmp_path: Path) -> None:
    path = tmp_path / "m.bag"
    write_bag(path, "ros1", [(BASE, BASE, [1.0] * 5)], odom=False)
    with pytest.raises(sources.SourceError, match=r"no LaserScan topic '/front'.*/scan"):
        sources.read_log(path, topic="/front")
    with pytest.raises(rosbag.BagError, match="is tf2_msgs/msg/TFMessage"):
        list(rosbag.read_rosbag(path, "/tf"))


# ---------------------------------------------------------------- sources


def test_read_log_sniffs_each_format(tmp_path: Path) -> None:
    (tmp_path / "a.csv").write_text(sick_line("1", [1] * 1081, raw=False) + "\n")
    (tmp_path / "b.txt").write_text("time 1 " + " ".join(["1.0"] * 721) + "\n")
    (tmp_path / "c.log").write_text(flaser(2, [1.0, 2.0], (0, 0, 0), "1.0") + "\n")
    assert [sources.sniff_format(tmp_path / n) for n in ("a.csv", "b.txt", "c.log")] == [
        "sick_csv", "hokuyo_text", "carmen"]
    beams = [len(next(r for r in sources.read_log(tmp_path / n) if isinstance(r, Scan)).ranges)
             for n in ("a.csv", "b.txt", "c.log")]
    assert beams == [1081, 721, 2]
    (tmp_path / "d.dat").write_bytes(b"\x00\x01garbage")
    with pytest.raises(sources.SourceError, match="not a log format"):
        sources.sniff_format(tmp_path / "d.dat")
    with pytest.raises(sources.SourceError, match="unknown sensor model"):
        sources.read_log(tmp_path / "a.csv", model="lms9000")


def test_read_sensor_uses_site_geometry_and_labels(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "SICK1.csv").write_text("1000;1;2;3;4;0\n900;1;2;3;4;5\n")
    (tmp_path / "logs" / "HOK1.txt").write_text("1000 10 20 30\n")
    bag = tmp_path / "logs" / "r.bag"
    write_bag(bag, "ros1", [(BASE, BASE, [1.0] * 5)])
    raw = {
        "site": {"name": "t"},
        "sensor": [
            {"id": "sick", "model": "sick_lms1xx", "source": "file:logs/SICK1.csv", "beams": 5,
             "angle_min_deg": -10.0, "angle_increment_deg": 5.0},
            {"id": "hok", "model": "hokuyo_utm30lx", "source": "file:logs/HOK1.txt", "beams": 3, "units": "m"},
            {"id": "bag", "model": "laserscan", "source": "rosbag:logs/r.bag", "topic": "/scan",
             "odom_topic": "/odom"},
        ],
    }
    site = parse_site(raw, tmp_path / "site.toml")
    reports: list[str] = []
    (s1,) = sources.read_sensor(site.sensor("sick"), report=reports.append)
    assert math.isclose(s1.angle_min, math.radians(-10)) and math.isclose(s1.angle_increment, math.radians(5))
    assert len(s1.ranges) == 5 and np.isnan(s1.ranges[4])
    assert reports == ["logs/SICK1.csv:2: time stamp goes backwards by 100.000 ms (line 1); scan skipped"]
    (h,) = sources.read_sensor(site.sensor("hok"))
    np.testing.assert_allclose(h.ranges, [10.0, 20.0, 30.0])  # units = "m" forced on the preprocessed form
    recs = list(sources.read_sensor(site.sensor("bag")))
    assert [type(r).__name__ for r in recs] == ["Scan", "Odom"]
    pose = sources.sensor_static_pose(site.sensor("bag"))
    assert pose is not None and math.isclose(pose.x, 0.5, abs_tol=1e-9)
    assert sources.sensor_static_pose(site.sensor("sick")) is None


# ---------------------------------------------------------------- damaged copies of simulated logs


@pytest.mark.parametrize("ts_form, log_form", [("iso", "raw"), ("epoch", "preprocessed")])
def test_damaged_simulated_logs(tmp_path: Path, ts_form: str, log_form: str) -> None:
    sim = pytest.importorskip("peopleflow.sim")
    from peopleflow.config import load_site

    site = load_site(sim.write_scenario(sim.presets.get("hall"), 4.0, tmp_path / "sim", seed=3,
                                        ts_form=ts_form, log_form=log_form))
    for sensor in site.sensors:
        clean = [s for s in sources.read_sensor(sensor) if isinstance(s, Scan)]
        lines = sensor.path.read_text().splitlines()
        assert len(clean) == len(lines) > 30
        sep = ";" if sensor.model == "sick_lms1xx" else " "
        fields = lines[12].split(sep)
        damaged = list(lines)
        cut = len(lines[5]) // 2
        while lines[5][cut - 1] == sep:  # cut inside a number (a trailing ';' is tolerated)
            cut -= 1
        damaged[5] = lines[5][:cut]                                              # line 6: truncated
        damaged[12] = sep.join(fields[:-3] + ["x1"] + fields[-2:])                # line 13: text in a field
        damaged[20] = sep.join(lines[20].split(sep)[:-1] + ["nan"])             # line 21: NaN
        damaged[24], damaged[25] = lines[25], lines[24]                          # lines 25/26 swapped
        damaged.insert(30, lines[29])                                            # line 31: duplicate of 30
        damaged.insert(10, "")                                                   # an empty line 11
        bad = tmp_path / f"damaged_{sensor.path.name}"
        bad.write_text("\n".join(damaged) + "\n")
        reports: list[str] = []
        stats = ReadStats()
        got = [s for s in sources.read_log(bad, model=sensor.model, report=reports.append, stats=stats)
               if isinstance(s, Scan)]
        n_fields = len(lines[5].split(sep))
        half = len(damaged[5].split(sep))
        assert reports[0] == f"{bad}:6: expected {n_fields} fields, got {half}"
        assert reports[1].startswith(f"{bad}:14: field {len(fields) - 2} is not")
        assert reports[2] == f"{bad}:22: NaN in field {n_fields}"
        assert reports[3].startswith(f"{bad}:27: time stamp goes backwards by ")
        assert reports[3].endswith("(line 26); scan skipped")
        assert reports[4] == f"{bad}:32: duplicate of line 31; scan skipped"
        assert len(reports) == 5
        assert (stats.bad, stats.backwards, stats.duplicates, stats.empty) == (3, 1, 1, 1)
        # every other scan comes out unchanged
        lost = {5, 12, 20, 24}  # 0-based indices in the clean log (line 25 sorts after 26 and is skipped)
        want = [s for i, s in enumerate(clean) if i not in lost]
        assert [s.stamp_ns for s in got] == [s.stamp_ns for s in want]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.ranges, b.ranges)
