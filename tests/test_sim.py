"""The simulator: ray casting, sensor models and clocks, crowd and gait, files it writes."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from peopleflow.config import load_site
from peopleflow.sim import SensorSpec, World, iter_simulation, presets, simulate, write_simulation
from peopleflow.sim.geometry import point_in_polygon, ray_circles, ray_segments
from peopleflow.sim.lidar import Lidar

# ---------------------------------------------------------------- geometry


def test_ray_segments_analytic():
    # A wall x = 2 for y in [-1, 1]: the beam at angle a hits at 2 / cos(a) while |2 tan a| <= 1.
    seg = np.array([[2.0, -1.0, 2.0, 1.0]])
    angles = np.radians([0.0, 20.0, -26.0, 30.0, 90.0, 180.0])
    d, idx, cos_inc = ray_segments(0.0, 0.0, angles, seg)
    assert d[0] == pytest.approx(2.0)
    assert d[1] == pytest.approx(2.0 / math.cos(math.radians(20.0)))
    assert d[2] == pytest.approx(2.0 / math.cos(math.radians(26.0)))
    assert np.isinf(d[3])  # 2 tan 30 = 1.15 > 1: passes the end of the wall
    assert np.isinf(d[4]) and np.isinf(d[5])  # parallel, and behind
    assert list(idx) == [0, 0, 0, -1, -1, -1]
    assert cos_inc[0] == pytest.approx(1.0)
    assert cos_inc[1] == pytest.approx(math.cos(math.radians(20.0)))


def test_ray_segments_nearest_of_many_and_offset_origin():
    segs = np.array([[5.0, -1.0, 5.0, 1.0], [3.0, -1.0, 3.0, 1.0], [0.0, 5.0, 2.0, 5.0]])
    d, idx, _ = ray_segments(1.0, 0.0, np.array([0.0, math.pi / 2]), segs)
    assert d[0] == pytest.approx(2.0) and idx[0] == 1  # the nearer of the two walls
    assert d[1] == pytest.approx(5.0) and idx[1] == 2


def test_ray_circles_analytic():
    centres = np.array([[3.0, 0.0]])
    tangent = math.asin(0.5 / 3.0)
    angles = np.array([0.0, tangent * 0.999, tangent * 1.001, math.pi])
    d, idx = ray_circles(0.0, 0.0, angles, centres, np.array([0.5]))
    assert d[0] == pytest.approx(2.5)
    assert d[1] == pytest.approx(math.sqrt(3.0**2 - 0.5**2), rel=0.02)  # near the tangent point
    assert np.isinf(d[2]) and np.isinf(d[3])
    assert list(idx) == [0, 0, -1, -1]
    # From inside a circle nothing is hit (a sensor is never inside a leg).
    d, _ = ray_circles(3.1, 0.0, np.array([0.0]), centres, np.array([0.5]))
    assert np.isinf(d[0])


def test_random_hits_lie_on_their_segment():
    rng = np.random.default_rng(3)
    segs = rng.uniform(-5, 5, (30, 4))
    angles = rng.uniform(-math.pi, math.pi, 500)
    d, idx, _ = ray_segments(0.0, 0.0, angles, segs)
    ok = np.isfinite(d)
    assert ok.sum() > 50
    p = np.column_stack([np.cos(angles[ok]), np.sin(angles[ok])]) * d[ok, None]
    s = segs[idx[ok]]
    # Distance from the hit point to its segment's line is zero, and it lies within the ends.
    e = s[:, 2:] - s[:, :2]
    cross = e[:, 0] * (p[:, 1] - s[:, 1]) - e[:, 1] * (p[:, 0] - s[:, 0])
    assert np.allclose(cross / np.hypot(e[:, 0], e[:, 1]), 0.0, atol=1e-9)
    u = np.sum((p - s[:, :2]) * e, axis=1) / np.sum(e * e, axis=1)
    assert np.all((u >= -1e-9) & (u <= 1 + 1e-9))


def test_point_in_polygon():
    sq = [(0, 0), (2, 0), (2, 2), (0, 2)]
    assert list(point_in_polygon([1, 3, -0.1, 1.9], [1, 1, 1, 0.1], sq)) == [True, False, False, True]


# ---------------------------------------------------------------- sensor model


def _wall_world() -> World:
    return World(segments=np.array([[2.0, -30.0, 2.0, 30.0]]))


def test_lidar_noise_free_ranges_and_leg_occlusion():
    spec = SensorSpec("s", "sick_lms1xx", noise_m=0.0, dropout=0.0, grazing_dropout=0.0, mixed_pixel=0.0,
                      jitter_ms=0.0)
    lid = Lidar(spec, _wall_world(), 0, np.random.default_rng(0))
    r, hit = lid.measure(np.zeros((0, 2)), np.zeros(0))
    a = lid.local_angles
    front = np.abs(a) < math.radians(80)
    assert np.allclose(r[front], 2.0 / np.cos(a[front]), rtol=1e-6)
    assert np.all(np.isnan(r[np.abs(a) > math.radians(90)]))  # nothing behind: no return
    # A leg at (1, 0) shadows the wall.
    r2, hit2 = lid.measure(np.array([[1.0, 0.0]]), np.array([0.07]))
    centre = int(np.argmin(np.abs(a)))
    assert r2[centre] == pytest.approx(0.93, abs=1e-5) and hit2[centre] == 0
    assert np.sum(hit2 == 0) == pytest.approx(2 * math.degrees(math.asin(0.07)) / 0.25, abs=2)


def test_lidar_noise_and_dropouts_are_as_configured():
    spec = SensorSpec("h", "hokuyo_utm30lx", noise_m=0.02, dropout=0.05, grazing_dropout=0.0, mixed_pixel=0.0)
    lid = Lidar(spec, _wall_world(), 0, np.random.default_rng(1))
    errs, drops, n = [], 0, 0
    a = lid.local_angles
    front = np.abs(a) < math.radians(60)
    for _ in range(40):
        r, _ = lid.measure(np.zeros((0, 2)), np.zeros(0))
        rf = r[front]
        drops += int(np.isnan(rf).sum())
        n += rf.size
        errs.append(rf[np.isfinite(rf)] - 2.0 / np.cos(a[front][np.isfinite(rf)]))
    e = np.concatenate(errs)
    assert np.std(e) == pytest.approx(0.02, rel=0.1)
    assert abs(np.mean(e)) < 0.002
    assert drops / n == pytest.approx(0.05, abs=0.01)


def test_clock_offset_and_drift():
    spec = SensorSpec("h", "hokuyo_utm30lx", time_offset_ms=25364.0, drift_ppm=100.0, jitter_ms=0.0)
    lid = Lidar(spec, _wall_world(), 1_000_000, np.random.default_rng(0))
    assert lid.stamp_ns(0.0) == (1_000_000 - 25364) * 1_000_000
    # After 1000 s a 100 ppm drift is 100 ms.
    assert lid.stamp_ns(1000.0) == (1_000_000 + 1_000_000 - 25364 + 100) * 1_000_000


# ---------------------------------------------------------------- a short hall run


@pytest.fixture(scope="module")
def hall_run():
    sc = presets.get("hall", crowd=2.0, stop_prob=0.6, stop_s=(3.0, 8.0))
    return simulate(sc, 40.0, seed=7)


def test_scan_counts_and_clocks(hall_run):
    res = hall_run
    assert [s.id for s in res.sensors] == ["sick", "hokuyo"]
    for info in res.sensors:
        scans = res.scans[info.id]
        # One scan per period, less the rare scans the logging host misses (0.05 %).
        expected = 40.0 * info.rate_hz
        assert expected * 0.995 - 1 <= len(scans) <= expected + 1
        dt = np.diff([s.stamp_ns for s in scans]) / 1e6
        assert np.all(dt > 0)
        assert np.median(dt) == pytest.approx(1000.0 / info.rate_hz, abs=1.0)
        assert [s.line for s in scans] == list(range(1, len(scans) + 1))
        assert len(scans[0].ranges) == info.beams
    epoch = res.scenario.start_epoch_ms
    ref_first = res.scans["sick"][0].stamp_ns / 1e6
    hok_first = res.scans["hokuyo"][0].stamp_ns / 1e6
    assert epoch <= ref_first < epoch + 41
    # t_ref = t_hokuyo + offset: the Hokuyo's first stamp is 25.364 s behind, within one period.
    assert epoch <= hok_first + 25364.0 < epoch + 101
    assert res.sensors[0].time_offset_ms == 0.0 and res.sensors[1].time_offset_ms == 25364.0
    assert (res.sensors[0].x, res.sensors[0].y, res.sensors[0].yaw) == (0.0, 0.0, 0.0)


def test_stamps_follow_true_time_on_each_clock():
    sc = presets.get("corridor", time_offsets={"hokuyo": -1234.5})
    for fr in iter_simulation(sc, 3.0, seed=1):
        offset = sc.sensor(fr.sensor).time_offset_ms
        assert fr.scan.stamp_ns / 1e6 + offset == pytest.approx(fr.t_ns / 1e6, abs=2.0)


def test_dropped_scans_leave_gaps():
    sc = presets.get("corridor", crowd=0.0)
    sc.sensors[0].scan_drop = 0.1
    res = simulate(sc, 10.0, seed=2)
    scans = res.scans["sick"]
    dt = np.diff([s.stamp_ns for s in scans]) / 1e6
    assert 200 < len(scans) < 245  # 250 acquisitions, ~10 % missed
    assert np.sum(dt > 60) == pytest.approx(250 - len(scans), abs=3)
    assert len(res.scans["hokuyo"]) in (99, 100, 101)


def test_people_are_returns_in_front_of_the_background(hall_run):
    res = hall_run
    sc = res.scenario
    seen = 0
    for spec in sc.sensors:
        lid = Lidar(spec, sc.world, 0)
        bg = lid.background
        for scan in res.scans[spec.id][::10]:
            r = scan.ranges.astype(np.float64)
            fg = np.isfinite(r) & (bg < spec.range_max) & (r < bg - 0.3)
            seen += int(fg.sum())
            # Never behind the wall (noise is a few cm).
            ok = np.isfinite(r) & (bg < spec.range_max)
            assert np.all(r[ok] < bg[ok] + 0.1)
    assert seen > 500


def test_legs_alternate_and_the_standing_leg_stays(hall_run):
    legs = defaultdict(list)
    for t, pid, leg, x, y in hall_run.truth_legs:
        legs[(pid, leg)].append((t, x, y))
    speed = {}
    for row in hall_run.truth_tracks:
        speed.setdefault(row.track_id, []).append(math.hypot(row.vx, row.vy))
    walkers = [p for p, v in speed.items() if len(v) > 100 and np.median(v) > 0.9]
    assert walkers
    for pid in walkers[:5]:
        a = np.array(legs[(pid, 0)])
        b = np.array(legs[(pid, 1)])
        va = np.hypot(*np.diff(a[:, 1:], axis=0).T)
        vb = np.hypot(*np.diff(b[:, 1:], axis=0).T)
        moving = (va + vb) > 0.01
        # At every moment of walking one leg stands (moves < 1 mm) while the other swings.
        assert np.mean(np.minimum(va, vb)[moving] < 1e-3) > 0.95
        # ... and they take turns: one swap per step of 0.4-0.9 m of walked path.
        swing = (va > vb)[moving]
        body = np.array([(r.x, r.y) for r in hall_run.truth_tracks if r.track_id == pid])
        path = float(np.sum(np.hypot(*np.diff(body, axis=0).T)))
        swaps = int(np.sum(swing[1:] != swing[:-1]))
        assert path / 0.9 - 2 <= swaps <= path / 0.4 + 2
        gap = np.hypot(*(a[:, 1:] - b[:, 1:]).T)
        assert 0.3 < np.percentile(gap, 99) < 0.85 and gap.max() < 0.95  # wider only in sharp turns


def test_truth_events_and_tracks(hall_run):
    res = hall_run
    portals = {p.name: p for p in res.portals}
    kinds = defaultdict(list)
    for e in res.truth_events:
        kinds[e.event].append(e)
    assert kinds["enter"] and kinds["exit"] and kinds["stop"] and kinds["walk"]
    for e in kinds["enter"] + kinds["exit"]:
        assert e.portal in portals
        assert point_in_polygon(e.x, e.y, portals[e.portal].polygon)[0], e
    for e in kinds["walk"] + kinds["stop"]:
        assert e.portal == ""
    # Every person entering during the run enters once, and a stopped person is reported stopped.
    entered = [e.track_id for e in kinds["enter"]]
    assert len(entered) == len(set(entered))
    by_track = defaultdict(list)
    for r in res.truth_tracks:
        by_track[r.track_id].append(r)
    # State follows speed, with hysteresis and a 0.3 s persistence (so a few rows lag).
    stop_speed = np.array([math.hypot(r.vx, r.vy) for r in res.truth_tracks if r.state == "stop"])
    walk_speed = np.array([math.hypot(r.vx, r.vy) for r in res.truth_tracks if r.state == "walk"])
    assert len(stop_speed) > 100 and np.mean(stop_speed < 0.35) > 0.97
    assert np.mean(walk_speed > 0.2) > 0.97
    walks = [r for r in res.truth_tracks if r.state == "walk" and math.hypot(r.vx, r.vy) > 0.5]
    err = [abs(math.remainder(r.heading - math.atan2(r.vy, r.vx), 2 * math.pi)) for r in walks]
    assert np.median(err) < 0.1
    assert all(-math.pi <= r.heading <= math.pi for r in res.truth_tracks)
    assert all(-math.pi <= e.angle <= math.pi for e in res.truth_events)
    # Truth rows carry the reference scans' stamps.
    ref_ms = {s.stamp_ns // 1_000_000 for s in res.scans["sick"]}
    assert {r.t_ms for r in res.truth_tracks} <= ref_ms


# ---------------------------------------------------------------- files


def _parse_ts(text: str) -> float:
    if text.isdigit():
        return float(text)
    dt = datetime.fromisoformat(text.replace(" ", "T")).replace(tzinfo=UTC)
    return dt.timestamp() * 1000.0


@pytest.mark.parametrize("ts_form,log_form", [("epoch", "raw"), ("iso", "preprocessed")])
def test_written_logs_parse_back(tmp_path: Path, ts_form: str, log_form: str):
    res = simulate(presets.get("corridor"), 4.0, seed=3)
    site_path = write_simulation(res, tmp_path, ts_form=ts_form, log_form=log_form)
    site = load_site(site_path)
    assert [s.id for s in site.sensors] == ["sick", "hokuyo"]
    assert site.reference.pose.x == 0.0 and site.sensors[1].pose is None
    assert len(site.portals) == 2 and site.calibration_file == tmp_path / "calibration.json"

    sick_lines = (tmp_path / "logs" / "sick.csv").read_text().splitlines()
    assert len(sick_lines) == len(res.scans["sick"])
    for line, scan in zip(sick_lines, res.scans["sick"], strict=True):
        f = line.split(";")
        assert len(f) == (1 + 21 + 1081 if log_form == "raw" else 1 + 1081)
        assert round(_parse_ts(f[0])) == scan.stamp_ns // 1_000_000
        mm = np.array(f[-1081:], dtype=np.int64)
        expect = np.nan_to_num(np.rint(scan.ranges.astype(np.float64) * 1000), nan=0).astype(np.int64)
        assert np.array_equal(mm, expect)
    hok_lines = (tmp_path / "logs" / "hokuyo.txt").read_text().splitlines()
    assert len(hok_lines) == len(res.scans["hokuyo"])
    for line, scan in zip(hok_lines[:20], res.scans["hokuyo"], strict=False):
        f = line.split(" ")
        if log_form == "raw":
            assert f[0] == "time" and len(f) == 2 + 721
            vals = np.array(f[-721:], dtype=np.float64)
        else:
            assert len(f) == 1 + 721
            vals = np.array(f[-721:], dtype=np.int64) / 1000.0
        assert round(_parse_ts(f[-722])) == scan.stamp_ns // 1_000_000
        expect = np.nan_to_num(np.rint(scan.ranges.astype(np.float64) * 1000) / 1000, nan=0)
        assert np.allclose(vals, expect, atol=1e-9)

    # The project's readers, where present, read the same scans back.
    try:
        from peopleflow.io.sources import read_sensor
    except ImportError:
        read_sensor = None
    if read_sensor is not None:
        for sensor in site.sensors:
            back = [s for s in read_sensor(sensor) if hasattr(s, "ranges")]
            orig = res.scans[sensor.id]
            assert len(back) == len(orig)
            assert [s.stamp_ns for s in back] == [s.stamp_ns for s in orig]
            a, b = back[5].ranges, orig[5].ranges
            assert np.array_equal(np.isnan(a), np.isnan(b))
            assert np.allclose(a[~np.isnan(a)], b[~np.isnan(b)], atol=6e-4)

    cal = json.loads((tmp_path / "truth" / "calibration.json").read_text())
    assert cal["reference"] == "sick"
    assert cal["sensors"]["hokuyo"]["time_offset_ms"] == 25364.0
    h = res.sensors[1]
    assert (cal["sensors"]["hokuyo"]["x"], cal["sensors"]["hokuyo"]["yaw"]) == (h.x, h.yaw)
    with open(tmp_path / "truth" / "tracks.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:8] == ["t_ms", "track_id", "x_m", "y_m", "vx_mps", "vy_mps", "heading_rad", "state"]
    assert len(rows) == len(res.truth_tracks)
    with open(tmp_path / "truth" / "events.csv") as fh:
        header = fh.readline().strip()
    assert header == "t_ms,track_id,event,x_m,y_m,angle_rad,portal"


def test_include_poses(tmp_path: Path):
    res = simulate(presets.get("corridor", crowd=0.0), 1.0)
    site = load_site(write_simulation(res, tmp_path, include_poses=True))
    p = site.sensors[1].pose
    assert (p.x, p.y, p.yaw) == pytest.approx((res.sensors[1].x, res.sensors[1].y, res.sensors[1].yaw), abs=1e-5)


def test_same_seed_same_result():
    a = simulate(presets.get("corridor"), 3.0, seed=5)
    b = simulate(presets.get("corridor"), 3.0, seed=5)
    c = simulate(presets.get("corridor"), 3.0, seed=6)
    assert all(np.array_equal(x.ranges, y.ranges, equal_nan=True) for x, y in zip(a.scans["sick"], b.scans["sick"],
                                                                                    strict=True))
    assert a.truth_tracks == b.truth_tracks
    assert a.truth_tracks != c.truth_tracks


def test_simulate_command_preset_and_site_file(tmp_path: Path):
    from peopleflow.cli import main

    out = tmp_path / "preset"
    assert main(["simulate", "corridor", "--duration", "2", "--out", str(out), "--seed", "1", "--quiet",
                 "--hokuyo-offset-ms", "1000"]) == 0
    assert load_site(out / "site.toml").sensors[1].id == "hokuyo"
    assert json.loads((out / "truth" / "calibration.json").read_text())["sensors"]["hokuyo"]["time_offset_ms"] == 1000.0

    site = tmp_path / "lab.toml"
    site.write_text("""
[site]
name = "lab"
[[sensor]]
id = "a"
model = "sick_lms1xx"
source = "sim"
pose = { x = 0.0, y = 0.0, yaw = 0.0 }
[[sensor]]
id = "b"
model = "hokuyo_utm30lx"
source = "sim"
pose = { x = 8.0, y = 0.5, yaw = 3.14159 }
time_offset_ms = 500.0
[[portal]]
name = "left"
polygon = [[-1.0, -2.0], [0.5, -2.0], [0.5, -1.0], [-1.0, -1.0]]
[[portal]]
name = "right"
polygon = [[7.0, 1.0], [9.0, 1.0], [9.0, 2.0], [7.0, 2.0]]
[sim]
boxes = [[-2.0, -3.0, 10.0, 3.0]]
pillars = [[4.0, 0.0, 0.2]]
walkable = [[1.0, -1.5, 7.0, 1.5]]
arrivals_per_min = 30
""")
    out2 = tmp_path / "lab"
    assert main(["simulate", str(site), "--duration", "3", "--out", str(out2), "--quiet"]) == 0
    s2 = load_site(out2 / "site.toml")
    assert s2.name == "lab" and [s.id for s in s2.sensors] == ["a", "b"]
    assert len((out2 / "logs" / "b.txt").read_text().splitlines()) == 30
    cal = json.loads((out2 / "truth" / "calibration.json").read_text())
    assert cal["sensors"]["b"]["time_offset_ms"] == 500.0


def test_simulate_command_bad_input(tmp_path: Path, capsys):
    from peopleflow.cli import main

    assert main(["simulate", "nowhere", "--duration", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]
    bad = tmp_path / "bad.toml"
    bad.write_text('[site]\nname = "x"\n[[sensor]]\nid = "a"\nmodel = "sick_lms1xx"\nsource = "file:a.csv"\n')
    assert main(["simulate", str(bad), "--duration", "1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.toml" in err[0] and "sim" in err[0]


def test_nobody_walks_through_walls(hall_run):
    world = hall_run.world
    assert world.floor
    xy = np.array([(r.x, r.y) for r in hall_run.truth_tracks])
    assert np.all(world.on_floor(xy[:, 0], xy[:, 1]))


def test_windowed_leg_casting_matches_brute_force():
    spec = SensorSpec("s", "sick_lms1xx", 1.0, -2.0, 0.7)
    lid = Lidar(spec, World(segments=np.zeros((0, 4))), 0, np.random.default_rng(0))
    rng = np.random.default_rng(4)
    centres = rng.uniform(-6, 6, (60, 2))
    radii = rng.uniform(0.05, 0.3, 60)
    d, idx = lid._legs(centres, radii)
    d_ref, idx_ref = ray_circles(spec.x, spec.y, lid.world_angles, centres, radii)
    assert np.allclose(d[np.isfinite(d_ref)], d_ref[np.isfinite(d_ref)])
    assert np.array_equal(np.isfinite(d), np.isfinite(d_ref))
    assert np.array_equal(idx, idx_ref)


def test_preset_overrides():
    sc = presets.get("hall", crowd=0.5, group_prob=0.0, time_offsets={"hokuyo": 10.0}, drift_ppm={"hokuyo": 5.0},
                     poses={"hokuyo": (3.0, -12.0, 3.0)}, ts_form="iso")
    base = presets.get("hall")
    assert sc.arrivals_per_min == pytest.approx(base.arrivals_per_min * 0.5)
    h = sc.sensor("hokuyo")
    assert (h.time_offset_ms, h.drift_ppm, h.x, h.y, h.yaw) == (10.0, 5.0, 3.0, -12.0, 3.0)
    assert sc.group_prob == 0.0 and sc.ts_form == "iso"
    with pytest.raises(KeyError):
        presets.get("hall", time_offsets={"nope": 1.0})
    with pytest.raises(KeyError):
        presets.get("atrium")
    with pytest.raises(ValueError):
        presets.get("hall", time_offsets={"sick": 5.0})


def test_occlusion_and_mixed_pixels():
    quiet = dict(noise_m=0.0, dropout=0.0, grazing_dropout=0.0, jitter_ms=0.0)
    lid = Lidar(SensorSpec("s", "sick_lms1xx", mixed_pixel=0.0, **quiet), _wall_world(), 0, np.random.default_rng(0))
    # Two legs in line with the beam at 0 deg: only the nearer one is seen.
    r, hit = lid.measure(np.array([[1.0, 0.0], [1.5, 0.0]]), np.array([0.07, 0.07]))
    assert set(hit[hit >= 0].tolist()) == {0}
    # Mixed pixels: with probability 1 every beam just beside a depth jump reads in between.
    lid = Lidar(SensorSpec("s", "sick_lms1xx", mixed_pixel=1.0, **quiet), _wall_world(), 0, np.random.default_rng(0))
    r, hit = lid.measure(np.array([[1.0, 0.0]]), np.array([0.07]))
    leg = np.flatnonzero(hit == 0)
    for far in (leg[0] - 1, leg[-1] + 1):
        assert 0.93 < r[far] < 2.0 / math.cos(lid.local_angles[far]) - 0.1


def test_truth_beams_count_returns_on_each_person():
    sc = presets.get("corridor", crowd=4.0)
    last_other = np.zeros(0, dtype=np.int64)
    checked = seen = 0
    for fr in iter_simulation(sc, 15.0, seed=4):
        if fr.truth is None:
            last_other = fr.hits
            continue
        for pid, beams in zip(fr.truth["pid"], fr.truth["beams"], strict=True):
            expect = int(np.sum(fr.hits == pid) + np.sum(last_other == pid))
            assert beams == expect
            checked += 1
            seen += beams > 0
    assert checked > 100 and seen > 0.8 * checked


def test_some_people_are_hidden_in_the_hall(hall_run):
    # Occlusion and the hallways' far ends: not everyone present is seen all the time.
    beams = np.array([r.beams for r in hall_run.truth_tracks])
    assert 0.01 < np.mean(beams == 0) < 0.5


@pytest.mark.parametrize("name", presets.NAMES)
def test_every_preset_runs_with_the_reference_at_the_origin(name: str):
    sc = presets.get(name)
    ref = sc.sensors[0]
    assert (ref.x, ref.y, ref.yaw, ref.time_offset_ms) == (0.0, 0.0, 0.0, 0.0)
    res = simulate(sc, 2.0, seed=1)
    for spec in sc.sensors:
        scans = res.scans[spec.id]
        assert len(scans) >= int(2.0 * spec.rate_hz) - 1
        # The background is there: most beams return something.
        assert np.mean(np.isfinite(scans[0].ranges)) > 0.5


def test_one_sensor_alone_sees_what_it_sees_in_the_full_run():
    sc = presets.get("corridor", crowd=3.0)
    full = [fr for fr in iter_simulation(sc, 4.0, seed=9) if fr.sensor == "hokuyo"]
    alone = list(iter_simulation(presets.get("corridor", crowd=3.0), 4.0, seed=9, only=["hokuyo"]))
    assert len(alone) == len(full) and {fr.sensor for fr in alone} == {"hokuyo"}
    for a, b in zip(alone, full, strict=True):
        assert a.scan.stamp_ns == b.scan.stamp_ns and a.scan.line == b.scan.line
        assert np.array_equal(a.scan.ranges, b.scan.ranges, equal_nan=True)
    with pytest.raises(KeyError):
        next(iter_simulation(sc, 1.0, only=["nope"]))


def test_crosses_segments():
    from peopleflow.sim.geometry import crosses_segments

    wall = np.array([[1.0, -1.0, 1.0, 1.0]])
    p = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0]])
    q = np.array([[2.0, 0.0], [0.5, 0.0], [2.0, 2.0]])
    assert list(crosses_segments(p, q, wall)) == [True, False, False]


def test_streamed_and_in_memory_writes_are_identical(tmp_path: Path):
    from peopleflow.sim import write_scenario

    a = write_scenario(presets.get("corridor"), 3.0, tmp_path / "a", seed=2).parent
    b = write_simulation(simulate(presets.get("corridor"), 3.0, seed=2), tmp_path / "b").parent
    for rel in ("logs/sick.csv", "logs/hokuyo.txt", "truth/tracks.csv", "truth/events.csv", "truth/legs.csv",
                "truth/calibration.json", "site.toml"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_site_file_errors_name_the_file(tmp_path: Path):
    from peopleflow.config import SiteError
    from peopleflow.sim import scenario_from_site

    base = '[site]\nname = "x"\n[[sensor]]\nid = "a"\nmodel = "sick_lms1xx"\nsource = "sim"\n'
    cases = {
        "nopose.toml": base + '[[sensor]]\nid = "b"\nmodel = "hokuyo_utm30lx"\nsource = "sim"\n',
        "refoffset.toml": base + "time_offset_ms = 5.0\n",
        "badwalls.toml": base + "[sim]\nwalls = [[1, 2, 3]]\n",
        "badform.toml": base + '[sim]\nts_form = "unix"\n',
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(SiteError) as err:
            scenario_from_site(p)
        assert name in str(err.value) and "\n" not in str(err.value)
