"""`peopleflow calibrate` on simulated sites with known truth: poses within 3 cm and 0.5 deg,
clock offsets within 10 ms, for several seeds, poses, offsets, crowd levels and both
timestamp forms; the command's files and errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from peopleflow import cli
from peopleflow.algorithms import icp
from peopleflow.calibration import CalibrationParams, SensorRecording, calibrate
from peopleflow.io.calibration_file import (
    CalibrationFileError,
    background_dir,
    load_background,
    read_calibration,
)
from peopleflow.sim import presets, simulate, write_simulation

POS_M, YAW_DEG, TIME_MS = 0.03, 0.5, 10.0


def _scenario(name: str, hokuyo_pose=None, **overrides):
    sc = presets.get(name, **overrides)
    if hokuyo_pose is not None:
        sc.sensors = [s if s.id != "hokuyo" else dataclasses.replace(s, x=hokuyo_pose[0], y=hokuyo_pose[1],
                                                                     yaw=hokuyo_pose[2]) for s in sc.sensors]
    return sc


def _errors(fit: dict, truth: dict) -> tuple[float, float, float]:
    dt, dyaw = icp.pose_distance((fit["x"], fit["y"], fit["yaw"]), (truth["x"], truth["y"], truth["yaw"]))
    return dt, math.degrees(dyaw), abs(fit["time_offset_ms"] - truth["time_offset_ms"])


def _check(doc: dict, truth: dict, label: str) -> None:
    assert doc["reference"] == truth["reference"]
    for sid, t in truth["sensors"].items():
        pos, yaw, dt = _errors(doc["sensors"][sid], t)
        print(f"{label} {sid}: position {pos * 100:.2f} cm, yaw {yaw:.3f} deg, time {dt:.2f} ms")
        assert pos <= POS_M and yaw <= YAW_DEG and dt <= TIME_MS, (label, sid, pos, yaw, dt, doc["sensors"][sid])


def _in_memory(sc, duration: float, seed: int) -> tuple[dict, dict]:
    res = simulate(sc, duration, seed=seed)
    recs = [SensorRecording.from_scans(s.id, res.scans[s.id]) for s in res.sensors]
    out = calibrate(recs, CalibrationParams(seed=seed))
    truth = {"reference": res.sensors[0].id,
             "sensors": {s.id: {"x": s.x, "y": s.y, "yaw": s.yaw, "time_offset_ms": s.time_offset_ms}
                         for s in res.sensors}}
    assert out.motion == "fixed"
    return out.to_json(), truth


def test_hall_in_memory():
    doc, truth = _in_memory(_scenario("hall"), 60.0, seed=0)
    _check(doc, truth, "hall seed 0")
    assert doc["sensors"]["hokuyo"]["icp_rmse_m"] < 0.02


@pytest.mark.slow
def test_spatial_temporal_iteration_with_foreground_correspondences():
    sc = _scenario("hall", time_offsets={"hokuyo": 3141.0})
    res = simulate(sc, 60.0, seed=8)
    recs = [SensorRecording.from_scans(s.id, res.scans[s.id]) for s in res.sensors]
    out = calibrate(recs, CalibrationParams(use_foreground="always", seed=8))
    assert out.sensors["hokuyo"].iterations >= 2  # pose and offset were iterated
    truth = {"reference": "sick", "sensors": {s.id: {"x": s.x, "y": s.y, "yaw": s.yaw,
                                                     "time_offset_ms": s.time_offset_ms} for s in res.sensors}}
    _check(out.to_json(), truth, "hall seed 8 foreground in ICP")


@pytest.mark.slow
def test_three_sensors():
    from peopleflow.sim.lidar import SensorSpec

    sc = _scenario("hall")
    sc.sensors = sc.sensors + [SensorSpec("sick2", "sick_lms1xx", 0.0, -10.5, 0.15, time_offset_ms=-777.0)]
    doc, truth = _in_memory(sc, 60.0, seed=11)
    _check(doc, truth, "hall + second SICK seed 11")


@pytest.mark.slow
def test_clock_drift_is_reported_for_a_long_recording():
    drift = 300.0  # ppm: the hokuyo's clock gains 18 ms a minute
    sc = _scenario("corridor", drift_ppm={"hokuyo": drift}, crowd=2.0)
    res = simulate(sc, 300.0, seed=9)
    recs = [SensorRecording.from_scans(s.id, res.scans[s.id]) for s in res.sensors]
    f = calibrate(recs, CalibrationParams(seed=9)).sensors["hokuyo"]
    truth0 = sc.sensor("hokuyo").time_offset_ms
    print(f"drift {f.drift_ppm} ppm (truth {drift}), offset at start {f.time_offset_start_ms} (truth {truth0})")
    assert f.drift_ppm is not None and abs(f.drift_ppm - drift) < 30.0
    assert abs(f.time_offset_start_ms - truth0) < TIME_MS
    # the constant offset is the best one over the recording: the truth at its middle
    assert abs(f.time_offset_ms - (truth0 - drift * 1e-6 * 150.0 * 1e3)) < TIME_MS


def test_command_on_a_written_site_iso_stamps(tmp_path, capsys):
    sc = _scenario("corridor", time_offsets={"hokuyo": -7321.0})
    site = write_simulation(simulate(sc, 60.0, seed=1), tmp_path / "site", ts_form="iso")
    # the site frame is not the reference sensor's frame here: every pose is composed with it
    ref_pose = (10.0, 5.0, 0.5)
    text = site.read_text()
    assert "pose = { x = 0.000000, y = 0.000000, yaw = 0.000000 }" in text
    site.write_text(text.replace("pose = { x = 0.000000, y = 0.000000, yaw = 0.000000 }",
                                 "pose = { x = 10.0, y = 5.0, yaw = 0.5 }", 1))
    out = tmp_path / "out" / "cal.json"
    png = tmp_path / "out" / "fig5.png"
    rc = cli.main(["calibrate", str(site), "--out", str(out), "--plot", str(png)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "hokuyo" in text and "time_offset" in text
    doc = json.loads(out.read_text())
    truth = json.loads((site.parent / "truth" / "calibration.json").read_text())
    for t in truth["sensors"].values():
        t["x"], t["y"], t["yaw"] = icp.compose(ref_pose, (t["x"], t["y"], t["yaw"]))
    _check(doc, truth, "corridor seed 1 iso, site frame moved")
    # the contract's keys, readable back
    cal = read_calibration(out)
    assert set(cal.sensors) == {"sick", "hokuyo"} and cal.reference == "sick"
    assert doc["sensors"]["sick"] == {"x": 10.0, "y": 5.0, "yaw": 0.5, "time_offset_ms": 0.0}
    # background artefacts with their provenance
    for sid in ("sick", "hokuyo"):
        model, prov = load_background(background_dir(out) / f"{sid}.npz")
        assert prov["sensor"] == sid and prov["scans"] > 100 and len(prov["file"]["sha256"]) == 64
        assert model.mean.dtype == np.float32 and np.isfinite(model.mean).mean() > 0.5
    assert png.stat().st_size > 20_000


def test_command_errors(tmp_path, capsys):
    assert cli.main(["calibrate", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.toml" in err[0]
    bad = tmp_path / "bad.toml"
    bad.write_text('[site]\nname = "x"\n[[sensor]]\nid = "a"\nmodel = "sick_lms1xx"\nsource = "file:missing.csv"\n')
    assert cli.main(["calibrate", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.csv" in err[0]
    live = tmp_path / "live.toml"
    live.write_text('[site]\nname = "x"\n[[sensor]]\nid = "a"\nmodel = "sick_lms1xx"\nsource = "sim"\n')
    assert cli.main(["calibrate", str(live)]) == 2
    assert "recorded source" in capsys.readouterr().err
    typo = tmp_path / "typo.toml"
    typo.write_text(live.read_text().replace('"sim"', '"file:bad.toml"') + '[calibration]\nmotoin = "moving"\n')
    assert cli.main(["calibrate", str(typo)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "typo.toml" in err[0] and "'motoin'" in err[0]
    broken = tmp_path / "cal.json"
    broken.write_text('{"reference": "a", "sensors": {"a": {"x": 0, "y": 0, "yaw": "north", "time_offset_ms": 0}}}')
    with pytest.raises(CalibrationFileError, match="yaw must be a finite number"):
        read_calibration(broken)


def test_nobody_walking_gives_the_pose_but_no_clock(tmp_path, capsys):
    sc = _scenario("corridor", crowd=0.0, warmup_s=0.0)
    site = write_simulation(simulate(sc, 20.0, seed=2), tmp_path / "site")
    out = tmp_path / "cal.json"
    assert cli.main(["calibrate", str(site), "--out", str(out)]) == 1
    assert "no clock offset found for hokuyo" in capsys.readouterr().err
    doc = json.loads(out.read_text())
    h = doc["sensors"]["hokuyo"]
    assert h["time_offset_found"] is False and h["time_offset_ms"] == 0.0
    assert any("time offset NOT found" in w for w in h["warnings"])


@pytest.mark.slow
@pytest.mark.parametrize("name,seed,overrides,pose,ts_form,duration", [
    ("hall", 1, {"crowd": 0.5}, None, "epoch", 90.0),
    ("hall", 2, {"crowd": 2.0, "time_offsets": {"hokuyo": 120_000.0}}, None, "iso", 60.0),
    ("hall", 3, {"time_offsets": {"hokuyo": -4321.0}}, (5.6, -10.0, -math.pi + 0.35), "epoch", 60.0),
    ("hall", 4, {"crowd": 1.5}, (5.5, -12.0, -math.pi - 0.2), "iso", 60.0),
    ("corridor", 5, {"crowd": 2.0, "time_offsets": {"hokuyo": 987.0}}, None, "epoch", 60.0),
])
def test_simulated_sites(tmp_path, name, seed, overrides, pose, ts_form, duration):
    sc = _scenario(name, hokuyo_pose=pose, ts_form=ts_form, **overrides)
    site = write_simulation(simulate(sc, duration, seed=seed), tmp_path / "site", ts_form=ts_form)
    out = tmp_path / "cal.json"
    assert cli.main(["calibrate", str(site), "--out", str(out), "--seed", str(seed)]) == 0
    truth = json.loads((site.parent / "truth" / "calibration.json").read_text())
    _check(json.loads(out.read_text()), truth, f"{name} seed {seed} {ts_form}")


def test_long_logs_are_thinned_evenly_while_read():
    from peopleflow.io.records import Scan

    scans = (Scan(i * 20_000_000, -1.0, 0.01, np.full(201, 3.0, np.float32)) for i in range(5000))
    rec = SensorRecording.from_scans("a", scans, max_scans=1000)
    assert 500 <= len(rec.stamps_ns) <= 1000
    assert len(set(np.diff(rec.stamps_ns).tolist())) == 1  # evenly spaced
    assert rec.stamps_ns[0] == 0 and rec.ranges.shape == (len(rec.stamps_ns), 201)
