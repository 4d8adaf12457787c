"""The live driver as a service of the graph: `peopleflow service <id>` against a fake sensor,
status counters, polite stop, and recovery when the sensor process dies and comes back."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from busutil import REPO, free_port, isolated_env, unique_site_name
from driverutil import assert_stream_sane, driver_running, site_for
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.drivers.common import DriverOptions
from peopleflow.fake_sensors.sick import FakeSick
from peopleflow.services.driver import make_client

# Bus and socket tests: fail with a traceback rather than hang a CI run.
pytestmark = pytest.mark.timeout(120)


async def until(cond, timeout: float, what: str) -> None:
    """Wait for cond() to hold, or fail saying what did not happen (no fixed sleep to guess)."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        await asyncio.sleep(0.02)


def test_options_from_the_site_file():
    o = DriverOptions.from_params({"stall_timeout_s": 2, "cluster": 9, "laser": {"intensities": True, "cluster": 2},
                                   "other": {"cluster": 5}}, "laser")
    assert o.stall_timeout_s == 2.0 and o.intensities is True and o.cluster == 2
    with pytest.raises(ValueError, match="intensities"):
        DriverOptions.from_params({"intensities": "yes"}, "laser")
    site = site_for("tcp://127.0.0.1:1", "hokuyo_utm30lx")
    with pytest.raises(ValueError, match="3-character"):
        make_client(site.sensors[0], DriverOptions(intensities=True, two_char=True), print, None)


def test_no_live_driver_for_a_generic_model(tmp_path):
    site = site_for("tcp://127.0.0.1:1", "laserscan")
    with pytest.raises(ValueError, match="no live driver"):
        make_client(site.sensors[0], DriverOptions(), print, None)


async def test_service_command_publishes_status_and_stops_politely(tmp_path, monkeypatch):
    fake = FakeSick(protocol="cola-a", rate=50.0, beams=541)
    fake.streaming_allowed.clear()  # until the driver's bus session has our subscriptions
    async with fake:
        site_file = tmp_path / "site.toml"
        site_file.write_text(
            f'[site]\nname = "{unique_site_name("svc")}"\n\n[[sensor]]\nid = "front"\nmodel = "sick_lms1xx"\n'
            f'source = "tcp://127.0.0.1:{fake.port}"\nprotocol = "cola-a"\n\n[driver]\nreliable = true\n',
            encoding="utf-8")
        site = load_site(site_file)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = isolated_env(endpoint)
        monkeypatch.setenv("PEOPLEFLOW_BUS", endpoint)
        async with Bus(site, "test", listen=True) as bus:
            scans_sub = bus.subscribe(bus.keys.scan("front"))
            status_sub = bus.subscribe(bus.keys.status("front"))
            end_sub = bus.subscribe(bus.keys.end("front"))
            proc = subprocess.Popen([sys.executable, "-m", "peopleflow.cli", "service", "front", "--site", str(site_file)],
                                    env=env, cwd=REPO, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            scans, status, ends = [], [], []

            async def collect(sub, out):
                async for _, m in sub.messages():
                    out.append(m)

            tasks = [asyncio.ensure_future(collect(scans_sub, scans)), asyncio.ensure_future(collect(status_sub, status)),
                     asyncio.ensure_future(collect(end_sub, ends))]
            try:
                assert not await bus.wait_for_services(["front"], timeout=30)
                # Its status reaching us means its session has our subscriptions (all declared
                # before it started): from the first scan on, none goes out unheard.
                await until(lambda: status, 30, "the driver's first status")
                fake.streaming_allowed.set()
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline and not (
                        len(scans) >= 60 and any("jitter_ms" in s.get("counters", {}) for s in status)):
                    assert proc.poll() is None, proc.stderr.read()
                    await asyncio.sleep(0.05)
                proc.send_signal(signal.SIGTERM)
                rc = await asyncio.to_thread(proc.wait, 15)
                # what it published last, after its last scan: the end marker and the final status
                await until(lambda: ends and status[-1]["state"] in ("done", "stopped"), 10,
                            "the end marker and the final status")
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                for t in tasks:
                    t.cancel()
    assert rc == 0, proc.stderr.read()
    assert len(scans) >= 60
    assert_stream_sane(scans)
    assert scans[0]["source"] == "front" and np.frombuffer(scans[0]["ranges"], "<f4").size == 541
    running = [s for s in status if s["state"] == "running" and "jitter_ms" in s["counters"]]
    assert running, status[-3:]
    c = running[-1]["counters"]
    assert c["connected"] is True and c["scans"] > 0 and c["damaged"] == 0
    assert abs(c["drift_ppm"]) < 1000 and c["jitter_ms"] >= 0 and isinstance(c["offset_ms"], float)
    assert status[-1]["state"] in ("done", "stopped")
    # The end-of-stream marker names the last scan published.
    assert [(e["stream"], e["last_seq"]) for e in ends] == [("sensor/front/scan", scans[-1]["seq"])]
    # Polite stop: unsubscribed and stopped measuring before closing.
    cmds = list(fake.stats.commands)
    assert cmds.count("sEN LMDscandata") == 2 and cmds[-1] == "sMN LMCstopmeas"


def start_fake_process(port: int, *signal_faults: str) -> subprocess.Popen:
    args = [sys.executable, str(REPO / "tools" / "fake_sensor.py"), "sick", "--port", str(port),
            "--protocol", "cola-b", "--rate", "50"]
    for f in signal_faults:
        args += ["--signal-fault", f]
    return subprocess.Popen(args, cwd=REPO, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, text=True)


async def test_sensor_killed_mid_scan_and_restarted_nothing_else_lost():
    port = free_port()
    fake = start_fake_process(port, "garbage", "kill")  # on the 1st and 2nd SIGUSR1
    fake2 = None
    try:
        assert "listening" in await asyncio.to_thread(fake.stdout.readline)
        site = site_for(f"tcp://127.0.0.1:{port}", "sick_lms1xx", "cola-b",
                        {"backoff_min_s": 0.1, "backoff_max_s": 0.4})
        async with driver_running(site) as run:

            def all_in_after_disconnect(n: int) -> bool:
                # the driver saw the device go (its n-th disconnect), and every scan it
                # published before reached us: nothing still on the way
                c = run.counters
                return c["disconnects"] >= n and not c["connected"] and len(run.scans) == c["scans"]

            await run.wait_for(lambda: len(run.scans) >= 20, 20, "scans before the garbage")
            fake.send_signal(signal.SIGUSR1)
            await run.wait_for(lambda: len(run.scans) >= 40, 20, "scans before the kill")
            disconnects = run.counters["disconnects"]
            fake.send_signal(signal.SIGUSR1)
            rc = await asyncio.to_thread(fake.wait, 20)
            assert rc == 3  # the fake died half-way through a telegram
            await run.wait_for(lambda: all_in_after_disconnect(disconnects + 1), 10, "the kill noticed")
            before = len(run.scans)
            away_from = time.time_ns()  # the last scan before the kill is in: stamped before now
            await asyncio.sleep(0.3)  # the sensor is gone for a while: nothing comes, nothing is made up
            assert len(run.scans) == before and run.counters["scans"] == before
            away_until = time.time_ns()  # the first scan after the restart is taken after now
            fake2 = start_fake_process(port)
            await run.wait_for(lambda: len(run.scans) >= before + 40, 20, "scans after the restart")
            fake2.send_signal(signal.SIGTERM)
            await asyncio.to_thread(fake2.wait, 10)
            await run.wait_for(lambda: all_in_after_disconnect(disconnects + 2), 10, "the polite close noticed")
        c = run.counters
    finally:
        for p in (fake, fake2):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert before >= 40
    # nothing else lost: every scan decoded was published, and every one published arrived
    assert c["decoded"] == c["scans"] == len(run.scans)
    assert_stream_sane(run.scans)
    dev = np.array([m["device_stamp_ns"] for m in run.scans], dtype=np.int64)
    steps = np.diff(dev)
    # One restart of the device clock; elsewhere one scan every 20 ms: nothing lost,
    # not during the garbage either.
    restarts = np.nonzero(steps < 0)[0]
    assert restarts.size == 1 and restarts[0] == before - 1
    ok = np.delete(steps, restarts)
    assert np.all((ok > 15_000_000) & (ok < 25_000_000)), ok[(ok <= 15_000_000) | (ok >= 25_000_000)]
    # The recording shows the gap: host stamps jump over the time the sensor was away
    # (less a scan period or two: a stamp is the scan's time, a little before it arrives).
    gap = run.scans[before]["stamp_ns"] - run.scans[before - 1]["stamp_ns"]
    assert gap > away_until - away_from - 50_000_000, (gap, away_until - away_from)
    assert c["damaged"] >= 1 and c["garbage_bytes"] > 0 and c["reconnects"] >= 1 and c["device_epochs"] == 2


def test_fake_sensor_command_rejects_a_bad_fault():
    r = subprocess.run([sys.executable, str(REPO / "tools" / "fake_sensor.py"), "hokuyo", "--port", "0",
                        "--fault", "meltdown@3"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "meltdown@3" in r.stderr and "disconnect" in r.stderr


def _device_scan(i: int, period: int, host_mono_ns: int):
    from peopleflow.drivers.common import DeviceScan

    return DeviceScan(host_mono_ns=host_mono_ns, device_ns=i * period, sync_device_ns=i * period,
                      modulus_ns=(1 << 32) * 1000, angle_min=0.0, angle_increment=0.01,
                      ranges=np.zeros(3, np.float32), intensities=None, range_min=0.0, range_max=1.0,
                      scan_time=0.02)


def _stamp_through_steps(steps: dict[int, int], n: int = 600) -> tuple[np.ndarray, object, list[str]]:
    """Stamps of n scans 20 ms apart (1 ms network delay) while the wall clock steps by
    steps[i] ns just before scan i; the clock is the Stamper's own, injected."""
    from peopleflow.services.driver import Stamper

    wall0, period = 1_700_000_000 * 10**9, 20_000_000
    offset = [wall0]  # wall - monotonic, as the injected clock reads it
    lines: list[str] = []
    st = Stamper(wall_minus_mono=lambda: offset[0], report=lines.append)
    out = []
    for i in range(n):
        offset[0] += steps.get(i, 0)
        out.append(st.stamp(_device_scan(i, period, 10**9 + i * period + 1_000_000))[0])
    return np.array(out), st, lines


def test_stamper_follows_a_wall_clock_step_at_once():
    wall0, period = 1_700_000_000 * 10**9, 20_000_000
    out, st, lines = _stamp_through_steps({300: 5 * 10**9})  # the wall clock jumps 5 s ahead half-way
    assert np.all(np.diff(out) > 0)
    # Right after the step the stamps are on the new wall time, not 5 s behind it.
    assert abs(out[301] - (wall0 + 5 * 10**9 + 10**9 + 301 * period)) < 3_000_000
    assert st.epochs == 1 and st.wall_steps == 1
    assert len(lines) == 1 and "forward by 5.000 s" in lines[0]


def test_stamper_keeps_time_across_a_backward_wall_clock_step():
    """The wall clock steps back an hour: the stamps must keep advancing with the scans
    (strictly increasing, ~one scan period apart), not sit at last + 1 ns for an hour;
    the step is reported once, and a later step forward brings them back onto the wall clock."""
    wall0, period, hour = 1_700_000_000 * 10**9, 20_000_000, 3600 * 10**9
    out, st, lines = _stamp_through_steps({300: -hour, 500: hour})
    steps = np.diff(out)
    assert np.all(steps > 0)
    assert np.all(np.abs(steps[:499] - period) < 2_000_000), steps[295:310]
    assert st.epochs == 1 and st.wall_steps == 2
    assert len(lines) == 2 and "back by 3600.000 s" in lines[0] and "ahead" in lines[0]
    # the step forward undid the step back: on the wall clock again, no jump
    assert abs(out[550] - (wall0 + 10**9 + 550 * period)) < 3_000_000 and st.lead_ms == 0.0


def test_stamper_catches_up_with_the_wall_clock_after_a_small_step_back():
    out, st, lines = _stamp_through_steps({100: -2 * 10**9}, n=3000)
    steps = np.diff(out)
    assert np.all(steps > 0) and np.all(np.abs(steps - 20_000_000) < 2_000_000)
    # 58 s after the step at 0.05 %: 29 ms of the 2 s paid back
    assert 1_960 < st.lead_ms < 1_980, st.lead_ms
    assert len(lines) == 1
