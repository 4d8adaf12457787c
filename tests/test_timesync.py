"""Time-sync service: publishes the calibration at start and every second; refines a
drifting clock offset live from the scans."""

from __future__ import annotations

import asyncio
import json

import pytest

from busutil import free_port, unique_site_name
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.services import timesync
from peopleflow.services.base import ServiceContext, ServiceOptions
from peopleflow.sim import presets, simulate


@pytest.fixture
def bus_env(monkeypatch):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("PEOPLEFLOW_BUS", endpoint)
    return endpoint


def _site(tmp_path, cal: dict | None):
    name = unique_site_name("ts")
    (tmp_path / "a.csv").write_text("")
    (tmp_path / "b.txt").write_text("")
    text = (f'[site]\nname = "{name}"\n'
            '[[sensor]]\nid = "sick"\nmodel = "sick_lms1xx"\nsource = "file:a.csv"\n'
            '[[sensor]]\nid = "hokuyo"\nmodel = "hokuyo_utm30lx"\nsource = "file:b.txt"\n'
            'pose = { x = 1.0, y = 2.0, yaw = 0.5 }\n'
            '[calibration]\nfile = "cal.json"\n')
    (tmp_path / "site.toml").write_text(text)
    if cal is not None:
        (tmp_path / "cal.json").write_text(json.dumps(cal))
    return load_site(tmp_path / "site.toml")


async def _collect(site, n: int, timeout: float = 10.0) -> list[dict]:
    async with Bus(site, "probe", listen=True) as probe:
        sub = probe.subscribe(probe.keys.calibration)
        async with Bus(site, "timesync") as bus:
            ctx = ServiceContext(site, "timesync", bus, ServiceOptions())
            task = asyncio.ensure_future(timesync.main(ctx))
            got = []
            try:
                async with asyncio.timeout(timeout):
                    async for _, msg in sub.messages():
                        got.append(msg)
                        if len(got) >= n:
                            break
            finally:
                ctx.stopping.set()
                assert await asyncio.wait_for(task, 5.0) == 0
    return got


async def test_publishes_the_calibration_file_every_second(tmp_path, bus_env):
    cal = {"reference": "sick", "sensors": {
        "sick": {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0},
        "hokuyo": {"x": 5.6, "y": -16.0, "yaw": -3.14, "time_offset_ms": 25364.0, "icp_rmse_m": 0.004}}}
    site = _site(tmp_path, cal)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    got = await _collect(site, 3)
    assert loop.time() - t0 < 8.0
    seqs = [m["seq"] for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + 3)) and seqs[0] <= 1  # the very first may race the probe's routes
    for m in got:
        messages.validate(m)
        assert m["kind"] == "calibration" and m["source"] == "timesync" and m["reference"] == "sick"
        assert m["sensors"]["hokuyo"] == cal["sensors"]["hokuyo"]


async def test_saved_background_models_are_published(tmp_path, bus_env):
    import numpy as np

    from peopleflow.algorithms.background import BackgroundModel
    from peopleflow.io.calibration_file import background_dir, save_background

    cal = {"reference": "sick", "sensors": {"sick": {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0}}}
    site = _site(tmp_path, cal)
    model = BackgroundModel(np.linspace(1, 5, 1081).astype(np.float32), np.full(1081, 0.02, np.float32),
                            np.full(1081, 7, np.int32), -2.356, 0.00436)
    save_background(background_dir(site.calibration_file), "sick", model, {"sensor": "sick"})
    async with Bus(site, "probe", listen=True) as probe:
        sub = probe.subscribe(probe.keys.background("sick"))
        async with Bus(site, "timesync") as bus:
            ctx = ServiceContext(site, "timesync", bus, ServiceOptions())
            task = asyncio.ensure_future(timesync.main(ctx))
            got = []
            try:
                async with asyncio.timeout(20):
                    async for _, m in sub.messages():
                        got.append(m)
                        break
            finally:
                ctx.stopping.set()
                await asyncio.wait_for(task, 5.0)
    msg = got[0]
    assert msg["kind"] == "background" and msg["sensor"] == "sick"
    np.testing.assert_array_equal(messages.f32_array(msg["mean"]), model.mean)
    np.testing.assert_array_equal(messages.i32_array(msg["count"]), model.count)


async def test_without_a_calibration_file_the_site_poses_are_published(tmp_path, bus_env):
    site = _site(tmp_path, None)
    got = await _collect(site, 1)
    assert got[0]["sensors"] == {"sick": {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0},
                                 "hokuyo": {"x": 1.0, "y": 2.0, "yaw": 0.5, "time_offset_ms": 0.0}}


def test_offset_tracker_follows_a_drifting_clock():
    drift_ppm = 400.0  # a bad clock: 24 ms per minute, so the change is clearly measurable
    sc = presets.get("corridor", drift_ppm={"hokuyo": drift_ppm}, crowd=2.0)
    res = simulate(sc, 80.0, seed=7)
    truth0 = sc.sensor("hokuyo").time_offset_ms
    cal = {s.id: {"x": s.x, "y": s.y, "yaw": s.yaw, "time_offset_ms": s.time_offset_ms} for s in res.sensors}
    cal["hokuyo"]["time_offset_ms"] = truth0 + 60.0  # the calibration file is 60 ms off by now
    p = timesync.TimesyncParams(window_s=30.0, every_s=10.0, learn_scans=300, gain=1.0)
    tr = timesync.OffsetTracker("hokuyo", "sick", cal, {}, p)
    # feed in true-time order, as a live bus would deliver them
    frames = sorted(((s.stamp_ns + (cal[sid]["time_offset_ms"] if sid == "hokuyo" else 0) * 1e6, sid, s)
                     for sid, lst in res.scans.items() for s in lst), key=lambda f: f[0])
    accepted = []
    for _, sid, s in frames:
        tr.add(sid, s.stamp_ns, s.angle_min, s.angle_increment, s.ranges)
        if tr.ready():
            new = tr.refine()
            if new is not None:
                cal["hokuyo"]["time_offset_ms"] = new
                accepted.append((s.stamp_ns, new))
    assert len(accepted) >= 3
    # the sensor clock runs fast by drift_ppm: the offset to add shrinks over time
    t_last_s = (accepted[-1][0] - res.scans["hokuyo"][0].stamp_ns) / 1e9
    window_mid = t_last_s - p.window_s / 2  # the estimate describes the data window
    expected = truth0 - drift_ppm * 1e-6 * window_mid * 1e3
    print("accepted offsets (ms):", [round(a[1], 1) for a in accepted], "expected last", round(expected, 1))
    assert abs(accepted[-1][1] - expected) < 10.0, (accepted, expected)
    assert tr.drift_ppm is not None and tr.drift_ppm < 0


def test_the_offset_tracker_is_a_pure_algorithm():
    """No bus, no clock, no files: it lives with the algorithms (the service re-exports it)."""
    from peopleflow.algorithms import offset_tracking

    assert timesync.OffsetTracker is offset_tracking.OffsetTracker
    assert issubclass(timesync.TimesyncParams, offset_tracking.RefineParams)


async def test_live_refinement_works_on_a_snapshot_one_at_a_time_and_survives_a_failure(monkeypatch):
    """Scans keep coming while a refinement runs in its thread (here: slowed to 50 ms); only one
    runs at a time; the first one fails, is reported once and counted, and later ones go on."""
    import threading
    import time
    from collections import Counter

    from peopleflow.algorithms import temporal

    sc = presets.get("corridor", drift_ppm={"hokuyo": 400.0}, crowd=2.0)
    res = simulate(sc, 50.0, seed=7)
    cal = {s.id: {"x": s.x, "y": s.y, "yaw": s.yaw, "time_offset_ms": s.time_offset_ms} for s in res.sensors}
    p = timesync.TimesyncParams(window_s=15.0, every_s=4.0, learn_scans=100, gain=1.0)
    tr = timesync.OffsetTracker("hokuyo", "sick", cal, {}, p)
    real = temporal.foreground_offset
    lock = threading.Lock()
    state = {"calls": 0, "running": 0, "most": 0, "added_meanwhile": 0}

    def slow(*args, **kwargs):
        with lock:
            state["calls"] += 1
            state["running"] += 1
            state["most"] = max(state["most"], state["running"])
            first = state["calls"] == 1
        try:
            time.sleep(0.05)
            if first:
                raise RuntimeError("deque mutated during iteration")
            return real(*args, **kwargs)
        finally:
            with lock:
                state["running"] -= 1

    monkeypatch.setattr(temporal, "foreground_offset", slow)
    reports: list[str] = []
    counts: Counter[str] = Counter()
    accepted: list[float] = []
    live = timesync.LiveRefinement({"hokuyo": tr}, reports.append, lambda name: counts.update([name]),
                                   lambda tid, t, ms: accepted.append(ms))
    frames = sorted(((s.stamp_ns + (cal[sid]["time_offset_ms"] if sid == "hokuyo" else 0) * 1e6, sid, s)
                     for sid, lst in res.scans.items() for s in lst), key=lambda f: f[0])
    meanwhile = 0
    for _, sid, s in frames:
        live.add(sid, s.stamp_ns, s.angle_min, s.angle_increment, s.ranges)
        meanwhile = meanwhile + 1 if live.busy else 0
        state["added_meanwhile"] += state["running"]
        live.poll()
        await asyncio.sleep(0)
        while live.busy and meanwhile >= 20:  # a bus delivers at the sensors' pace, not all at once
            await asyncio.sleep(0.005)
    while live.busy:
        await asyncio.sleep(0.01)
    await live.close()
    assert state["calls"] >= 3 and state["most"] == 1, state
    assert state["added_meanwhile"] > 0, "scans came while a refinement ran"
    assert counts["refine_errors"] == 1 and len(reports) == 1 and "RuntimeError" in reports[0], reports
    assert len(accepted) >= 2, "refinement goes on after a failure"
