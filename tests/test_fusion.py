"""Fusion on the reference clock with watermarks: frames come out in time order only
when every live sensor has delivered data past them (or ended); live, a frame waits for
the scans nearest to it, at most max_wait; poses and clock offsets are applied."""

from __future__ import annotations

import math

import numpy as np

from peopleflow.algorithms.fusion import (
    FreeSpace,
    Fuser,
    FusionParams,
    SensorPoints,
    apply_pose,
    compensate,
    visible,
)

MS = 1_000_000


def sp(sensor: str, t_ms: float, seq: int, pts=((1.0, 0.0),)) -> SensorPoints:
    p = np.array(pts, dtype=float).reshape(-1, 2)
    return SensorPoints(sensor, int(t_ms * MS), seq, p, np.ones(len(p)))


def test_frames_wait_for_the_slow_sensor_then_come_in_order():
    f = Fuser("ref", ["ref", "other"], FusionParams(window_ms=60))
    for k in range(5):  # the reference races ahead (25 Hz)
        f.add(sp("ref", 40 * k, k))
    assert f.poll() == []  # nothing from "other" yet: every frame waits
    f.add(sp("other", 50, 0, ((5.0, 5.0),)))  # other's first scan, past frames 0 and 40
    out = f.poll()
    assert [fr.t_ns // MS for fr in out] == [0, 40]
    assert out[1].scan_seqs == {"ref": 1, "other": 0}
    assert len(out[1].points) == 2
    f.add(sp("other", 150, 1))
    assert [fr.t_ns // MS for fr in f.poll()] == [80, 120]
    f.end("other")
    assert [fr.t_ns // MS for fr in f.poll()] == [160]


def test_window_and_acks():
    f = Fuser("ref", ["ref", "other"], FusionParams(window_ms=30))
    f.add(sp("other", 0, 0, ((9.0, 9.0),)))
    f.add(sp("other", 100, 1, ((9.0, 9.0),)))
    f.add(sp("ref", 50, 0))
    fr = f.poll()[0]
    assert "other" not in fr.scan_seqs and len(fr.points) == 1  # both of other's scans are 50 ms away
    assert fr.acks == {"other": 0, "ref": 0}  # scans at or before the frame are done with


def test_live_max_wait_and_dead_sensor():
    p = FusionParams(max_wait_ms=100, dead_after_ms=1000)
    f = Fuser("ref", ["ref", "other"], p)
    f.add(sp("other", 0, 0), wall=0.0)
    f.add(sp("ref", 40, 0), wall=0.05)
    assert f.poll(wall=0.1) == []  # waiting for other (it was heard 0.1 s ago)
    assert len(f.poll(wall=0.16)) == 1  # waited max_wait: out without it
    f.add(sp("ref", 80, 1), wall=2.0)
    assert len(f.poll(wall=2.0)) == 1  # other silent for 2 s: not waited for at all


def test_flush_and_pose():
    f = Fuser("ref", ["ref", "other"])
    f.add(sp("ref", 0, 0))
    assert f.poll() == []
    assert len(f.poll(flush=True)) == 1
    q = apply_pose(np.array([[1.0, 0.0]]), 2.0, 3.0, math.pi / 2)
    assert np.allclose(q, [[2.0, 4.0]])


def test_motion_compensation_moves_points_of_tracked_people():
    pts = np.array([[0.96, 0.0], [5.0, 5.0]])
    out = compensate(pts, 0.04, np.array([[1.0, 0.0]]), np.array([[1.0, 0.0]]), 0.5)
    assert np.allclose(out, [[1.0, 0.0], [5.0, 5.0]])


def test_free_space_tells_occluded_from_gone():
    angles_min, inc = -math.pi / 2, math.radians(0.25)
    r = np.full(721, 8.0, dtype=np.float32)
    r[355:366] = 2.0  # someone at 2 m straight ahead
    fs = FreeSpace.from_scan(r, angles_min, inc, (0.0, 0.0, 0.0))
    pts = np.array([[4.0, 0.0], [4.0, 2.0], [9.0, 0.0]])
    assert visible([fs], pts).tolist() == [False, True, False]  # behind the person; in view; behind the wall


def test_live_frames_wait_only_for_the_scans_nearest_in_time():
    def fuser(**kw) -> Fuser:
        f = Fuser("ref", ["ref", "other"], FusionParams(window_ms=60, **kw))
        for k in range(4):  # other at 10 Hz: its period is learnt from its stamps
            f.add(sp("other", 100 * k, k, ((5.0, 5.0),)), wall=0.1 * k)
        return f

    f = fuser()  # default: a live frame waits, at most max_wait_ms, for the scans nearest to it
    f.add(sp("ref", 340, 0), wall=0.34)
    out = f.poll(wall=0.34)  # other's latest (300) is nearer than its next (400): out at once
    assert len(out) == 1 and out[0].scan_seqs == {"ref": 0, "other": 3}
    f.add(sp("ref", 380, 1), wall=0.38)
    assert f.poll(wall=0.38) == []  # other's next scan (400) will be nearer than 300: it waits
    f.add(sp("other", 400, 4, ((5.0, 5.0),)), wall=0.40)
    out = f.poll(wall=0.40)
    assert len(out) == 1 and out[0].scan_seqs == {"ref": 1, "other": 4}  # the scan --fast takes
    f.add(sp("ref", 460, 2), wall=0.46)
    assert f.poll(wall=0.50) == []  # waiting for other's scan at 500 ...
    out = f.poll(wall=0.57)  # ... which is late: out after max_wait_ms (100) with the latest
    assert len(out) == 1 and out[0].scan_seqs == {"ref": 2, "other": 4}
    # max_wait_ms = 0: never waits, other's latest scan joins (90 ms old: inside 1.5 periods)
    g = fuser(max_wait_ms=0)
    g.add(sp("ref", 390, 0), wall=0.39)
    out = g.poll(wall=0.39)
    assert len(out) == 1 and out[0].scan_seqs == {"ref": 0, "other": 3}
    assert np.allclose(out[0].points[out[0].sensor_of == 1], [[5.0, 5.0]])  # not moved: compensate is off
    # with compensate, an old scan's points are moved by the track's velocity over their age
    h = fuser(max_wait_ms=0, compensate=True)
    h.add(sp("ref", 390, 0), wall=0.39)
    fr = h.poll(wall=0.39, motion=(np.array([[5.09, 5.0]]), np.array([[1.0, 0.0]])))[0]
    assert np.allclose(fr.points[fr.sensor_of == 1], [[5.09, 5.0]])
    # --fast keeps the strict order: the same frame waits for other's data past it
    g = Fuser("ref", ["ref", "other"], FusionParams(window_ms=60))
    g.add(sp("other", 300, 0))
    g.add(sp("ref", 390, 0))
    assert g.poll() == []


def test_a_batch_of_scans_with_a_bad_one_keeps_the_others():
    """The fusion service runs a batch of one sensor's scans as one stack; a scan with the
    wrong beam count or a missing field is reported (with its seq) and the rest go on."""
    from peopleflow import messages
    from peopleflow.algorithms.detectors import BackgroundDetector
    from peopleflow.algorithms.pipeline import Params, SensorCal, SensorStage
    from peopleflow.stages import FusionStage

    n = 181
    model = type("M", (), {"mean": np.full(n, 5.0, np.float32), "std": np.full(n, 0.02, np.float32)})()
    stage = SensorStage("a", BackgroundDetector(model), SensorCal(1.0, 2.0, math.pi / 2))

    def scan(seq: int, beams: int = n) -> dict:
        r = np.full(beams, 5.0, np.float32)
        r[87:94] = 2.0  # a leg straight ahead
        return messages.make("scan", "a", seq, 1_000 + seq * 40 * MS, sensor="a", angle_min=-math.pi / 2,
                             angle_increment=math.pi / (n - 1), ranges=messages.f32_bytes(r))

    msgs = [scan(0), scan(1), scan(2, beams=100), scan(3), scan(4)]
    del msgs[4]["angle_min"]
    reports: list[str] = []
    fusion = FusionStage("a", Params(), {"a": stage}, live=False, report=reports.append)
    out = fusion._detect(stage, msgs)
    assert [m["seq"] for _, _, m in out] == [0, 1, 3]
    assert len(reports) == 2 and "scan 2" in reports[0] and "100 beams" in reports[0] and "scan 4" in reports[1]
    for sp_, det, _ in out:
        assert len(det) == 7
        # 2 m straight ahead of a sensor at (1, 2) facing +y: around (1, 4) in the site frame
        assert np.allclose(sp_.points.mean(axis=0), [1.0, 4.0], atol=0.05)
        assert sp_.free is not None and np.isfinite(sp_.free.ranges).all()
