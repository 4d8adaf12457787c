"""One chain: `peopleflow run --fast` writes byte for byte what the in-process chain
(peopleflow.chain, the same stage objects) writes on the same input, run after run, on a
fixed site and on a robot whose odometry interleaves with its scans; and the quality
figures are scored on what `run` wrote."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from busutil import PEOPLEFLOW, free_port, isolated_env, unique_site_name
from peopleflow import evaluation as ev
from peopleflow.chain import Chain, records_of_site
from peopleflow.config import load_site
from peopleflow.io.sources import read_sensor
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario

CSVS = ("tracks.csv", "events.csv", "detections.csv")


def run_fast(site: Path, out: Path) -> dict[str, bytes]:
    r = subprocess.run([PEOPLEFLOW, "run", str(site), "--out", str(out), "--fast"],
                       env=isolated_env(f"tcp/127.0.0.1:{free_port()}"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return {name: (out / name).read_bytes() for name in CSVS}


def in_process(site_path: Path, out: Path) -> dict[str, bytes]:
    site = load_site(site_path)
    Chain.from_site(site).replay(records_of_site(site)).finish().write_csvs(out)
    return {name: (out / name).read_bytes() for name in CSVS}


def assert_same(a: dict[str, bytes], b: dict[str, bytes], what: str) -> None:
    for name in CSVS:
        if a[name] != b[name]:
            la, lb = a[name].decode().splitlines(), b[name].decode().splitlines()
            first = next((i for i, (x, y) in enumerate(zip(la, lb, strict=False)) if x != y), min(len(la), len(lb)))
            pytest.fail(f"{what}: {name} differs at line {first + 1} ({len(la)} vs {len(lb)} lines):\n"
                        f"  {la[first] if first < len(la) else '<end>'}\n  {lb[first] if first < len(lb) else '<end>'}")


@pytest.fixture(scope="module")
def hall(tmp_path_factory) -> Path:
    """60 s of the simulated hall, calibrated as a user does (backgrounds from the whole log)."""
    folder = tmp_path_factory.mktemp("golden_hall")
    site = write_scenario(presets.get("hall"), 60.0, folder, seed=4, include_poses=True)
    site.write_text(site.read_text().replace('name = "hall"', f'name = "{unique_site_name("g")}"'))
    r = subprocess.run([PEOPLEFLOW, "calibrate", str(site)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return site


@pytest.fixture(scope="module")
def hall_run(hall, tmp_path_factory) -> tuple[Path, dict[str, bytes]]:
    out = tmp_path_factory.mktemp("golden_run") / "out"
    return out, run_fast(hall, out)


@pytest.mark.slow
def test_run_fast_writes_what_the_in_process_chain_writes_on_a_hall(hall, hall_run, tmp_path):
    first = hall_run[1]
    assert first["tracks.csv"].count(b"\n") > 100, "people were tracked"
    assert_same(first, run_fast(hall, tmp_path / "run2"), "two runs of run --fast")
    assert_same(first, in_process(hall, tmp_path / "chain"), "run --fast and the in-process chain")


@pytest.mark.slow
def test_run_fast_tracks_the_hall_well(hall, hall_run):
    """The quality figures of what users get: scored on run's own tracks.csv."""
    truth = ev.read_tracks(hall.parent / "truth" / "tracks.csv")
    ev.mark_visible(truth)
    mot = ev.clear_mot(truth, ev.read_tracks(hall_run[0] / "tracks.csv"), 0.5)
    assert mot.mota >= 0.85, mot
    assert mot.id_switches <= 0.02 * mot.gt, mot


def write_robot_bag(site_path: Path, out: Path) -> Path:
    """A robot: the simulated hall's Hokuyo scans in a ROS 1 bag, with odometry at 50 Hz (five
    messages per scan, in record order) of a platform that drives and turns."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    site = load_site(site_path)
    scans = [r for r in read_sensor(site.sensor("hokuyo"))]
    Hdr, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    V3, Q, P = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Point"]

    def header(ns: int, frame: str):
        return Hdr(seq=0, stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame)

    def odom(ns: int):
        t = (ns - scans[0].stamp_ns) / 1e9
        yaw = 0.05 * t
        pose = T["geometry_msgs/msg/Pose"](position=P(x=0.4 * t, y=0.1 * math.sin(t), z=0.0),
                                           orientation=Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        return T["nav_msgs/msg/Odometry"](
            header=header(ns, "odom"), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=V3(x=0.4, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.05)),
                covariance=np.zeros(36)))

    path = out / "robot.bag"
    with Writer(path) as w:
        scan_c = w.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=ts)
        odom_c = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for k, s in enumerate(scans):
            for j in range(5):  # the odometry of the 100 ms before this scan, then the scan
                t = s.stamp_ns - (4 - j) * 20_000_000
                w.write(odom_c, t, ts.serialize_ros1(odom(t), "nav_msgs/msg/Odometry"))
            m = T["sensor_msgs/msg/LaserScan"](
                header=header(s.stamp_ns, "laser"), angle_min=s.angle_min,
                angle_max=s.angle_min + s.angle_increment * (len(s.ranges) - 1), angle_increment=s.angle_increment,
                time_increment=0.0, scan_time=0.1, range_min=0.05, range_max=30.0,
                ranges=np.nan_to_num(s.ranges, nan=0.0).astype(np.float32), intensities=np.zeros(0, np.float32))
            w.write(scan_c, s.stamp_ns + 1 + k % 3, ts.serialize_ros1(m, "sensor_msgs/msg/LaserScan"))
    return path


@pytest.mark.slow
def test_run_fast_on_a_robot_bag_is_the_same_every_time_and_as_the_chain(hall, tmp_path):
    bag = write_robot_bag(hall, tmp_path)
    site = tmp_path / "robot.toml"
    site.write_text(f'[site]\nname = "{unique_site_name("r")}"\n[[sensor]]\nid = "laser"\nmodel = "laserscan"\n'
                    f'source = "rosbag:{bag.name}"\nodom_topic = "/odom"\n')
    runs = [run_fast(site, tmp_path / f"run{k}") for k in range(3)]
    header = runs[0]["tracks.csv"].split(b"\n", 1)[0]
    assert header.endswith(b",sx_m,sy_m"), "a mobile reference adds its own frame's columns"
    assert runs[0]["detections.csv"].count(b"\n") > 100
    assert_same(runs[0], runs[1], "two runs of run --fast on a robot bag")
    assert_same(runs[0], runs[2], "three runs of run --fast on a robot bag")
    assert_same(runs[0], in_process(site, tmp_path / "chain"), "run --fast and the in-process chain on a robot bag")
