"""Hokuyo SCIP 2.0 driver against a fake UTM-30LX built from the SCIP 2.0 specification:
encodings, per-line checksums, values straddling lines, the 24-bit time stamp wrap,
faults, serial (pseudo-terminal) transport."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from driverutil import assert_stream_sane, driver_running, site_for
from peopleflow.drivers import hokuyo_scip as scip
from peopleflow.drivers.common import DriverOptions
from peopleflow.drivers.hokuyo import HokuyoClient
from peopleflow.drivers.transport import connector
from peopleflow.fake_sensors.hokuyo import FakeHokuyo

WRAP_MS = 1 << 24

# Bus and socket tests: fail with a traceback rather than hang a CI run.
pytestmark = pytest.mark.timeout(120)


# ------------------------------------------------------------------ codec


def test_encodings_and_checksums_follow_the_spec():
    # Worked examples: "00" -> checksum 'P'; 1234 in 3 chars = 0x30 + (0, 19, 18) = "0CB".
    assert scip.status_line("00") == b"00P\n" and scip.status_line("99") == b"99b\n"
    assert scip.encode_int(1234, 3) == b"0CB" and scip.decode_int(b"0CB") == 1234
    assert scip.encode_int(4095, 2) == b"oo" and scip.decode_int(b"oo") == 4095
    v = np.array([0, 1, 63, 64, 4095, 262143])
    for chars in (3, 4):
        np.testing.assert_array_equal(scip.decode_values(scip.encode_values(v, chars), chars), v)
    with pytest.raises(ValueError):
        scip.encode_values([4096], 2)
    with pytest.raises(scip.ScipError):
        scip.decode_values(b"0C", 3)


def test_values_straddling_line_ends_and_checksum_errors():
    req = scip.parse_request("MD0000108001000")
    assert req is not None and req.steps == 1081 and req.chars == 3
    mm = np.arange(1081) * 37 % 60000 + 23
    block = scip.encode_scan(req, 0, WRAP_MS - 1, mm)
    lines = block.split(b"\n")
    data_lines = lines[3:-2]
    assert all(len(x) == 65 for x in data_lines[:-1])  # 64 characters + checksum
    assert 64 % 3 != 0  # so values do straddle line ends
    resp = scip.parse_response(block.rstrip(b"\n").split(b"\n"))
    s = scip.decode_scan(resp, req)
    np.testing.assert_array_equal(s.distances, mm)
    assert s.timestamp_ms == WRAP_MS - 1
    bad = bytearray(block)
    i = block.index(data_lines[5])
    bad[i + 20] = 0x30 + ((bad[i + 20] - 0x30 + 1) & 0x3F)
    with pytest.raises(scip.ScipError, match="checksum"):
        scip.decode_scan(scip.parse_response(bytes(bad).rstrip(b"\n").split(b"\n")), req)
    cut = block[: len(block) // 2] + b"\n\n"
    with pytest.raises(scip.ScipError):
        scip.decode_scan(scip.parse_response(cut.rstrip(b"\n").split(b"\n")), req)


def test_pp_gives_the_angles():
    body = b"".join(scip.info_line(k, v) for k, v in (
        ("MODL", "UTM-30LX"), ("DMIN", "23"), ("DMAX", "60000"), ("ARES", "1440"),
        ("AMIN", "0"), ("AMAX", "1080"), ("AFRT", "540"), ("SCAN", "2400")))
    info = scip.parse_info(body.rstrip(b"\n").split(b"\n"))
    p = scip.Params.from_info(info)
    assert math.degrees(p.angle(p.amin)) == pytest.approx(-135.0)
    assert math.degrees(p.angle(p.amax)) == pytest.approx(135.0)
    assert math.degrees(p.angle(1) - p.angle(0)) == pytest.approx(0.25)
    assert p.scan_time == pytest.approx(0.025)
    r = scip.ranges_m(np.array([1, 22, 23, 1500, 60000, 65000]), p)
    np.testing.assert_array_equal(np.isnan(r), [True, True, False, False, False, True])
    with pytest.raises(scip.ScipError):
        scip.parse_info([b"DMIN:23;X"])


# ------------------------------------------------------------------ over the bus


def expected_ranges(fake: FakeHokuyo, stamp_ms: int) -> np.ndarray:
    mm, _ = fake.sent[stamp_ms]
    r = mm.astype(np.float64) / 1000.0
    r[(mm < 23) | (mm > 60000)] = np.nan
    return r.astype(np.float32)


async def test_timestamp_wrap_exact_values_and_faults():
    # The 24-bit ms clock starts 1.5 s before it wraps (a real one wraps every ~4.66 h).
    fake = FakeHokuyo(rate=40.0, beams=1081, start_ms=WRAP_MS - 1500)
    fake.record = True
    async with fake:
        site = site_for(f"tcp://127.0.0.1:{fake.port}", "hokuyo_utm30lx", driver_params={"stall_timeout_s": 0.5})
        async with driver_running(site) as run:
            await run.wait_for(lambda: len(run.scans) >= 80, 10, "scans across the wrap")
            for kind in ("checksum", "garbage", "truncate", "disconnect", "powercycle"):
                n = len(run.scans)
                fake.inject(kind)
                await run.wait_for(lambda n=n: len(run.scans) >= n + 8, 10, f"scans after {kind}")
            fake.streaming_allowed.clear()
            await asyncio.sleep(0.3)
        c = run.counters
    assert_stream_sane(run.scans)
    dev = np.array([m["device_stamp_ns"] for m in run.scans], dtype=np.int64)
    raw_ms = [int(d // 1_000_000) % WRAP_MS for d in dev]
    # Across the wrap the device time stays continuous (no 4.66 h jump back) ...
    # The power cycle restarts the device clock at 0: exactly one step back, at the end.
    back = np.nonzero(np.diff(dev) <= 0)[0]
    assert back.size == 1 and dev[back[0] + 1] < 1_000_000_000 and c["device_epochs"] == 2
    before = dev[: back[0] + 1]
    assert before.max() > WRAP_MS * 1_000_000  # went past the wrap ...
    assert np.diff(before).max() < 1_000_000_000  # ... continuously (the reconnect gap, not 4.66 h)
    # ... and the host stamps step with it.
    st = np.diff([m["stamp_ns"] for m in run.scans])[: back[0]]
    assert np.median(np.abs(st - np.diff(before))) < 5_000_000
    # Exactly the intact scans the sensor sent, in order, with their exact values.
    sent = list(fake.stats.sent_ids)
    assert raw_ms == sent, ([x for x in sent if x not in raw_ms], fake.stats, c)
    for m, ms in zip(run.scans, raw_ms, strict=True):
        got = np.frombuffer(m["ranges"], dtype="<f4")
        np.testing.assert_array_equal(got, expected_ranges(fake, ms))
    first = run.scans[0]
    assert math.degrees(first["angle_min"]) == pytest.approx(-135.0)
    assert math.degrees(first["angle_increment"]) == pytest.approx(0.25)
    assert first["range_min"] == pytest.approx(0.023) and first["range_max"] == pytest.approx(60.0)
    assert c["damaged"] >= 3 and c["reconnects"] >= 2 and c["garbage_bytes"] > 0
    assert "QT" in fake.stats.commands and "PP" in fake.stats.commands


# ------------------------------------------------------------------ client alone


async def collect_with_client(fake: FakeHokuyo, connect, options: DriverOptions, n: int):
    scans = []
    client = HokuyoClient(connect, scans.append, None, options)
    stop = asyncio.Event()
    task = asyncio.ensure_future(client.run(stop))
    try:
        deadline = asyncio.get_running_loop().time() + 15.0  # generous: CI hosts get loaded
        while len(scans) < n and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.01)
    finally:
        stop.set()
        await asyncio.wait_for(task, 5.0)
    return client, scans


@pytest.mark.parametrize("mode", ["ME", "MS", "cluster"])
async def test_me_intensities_ms_two_char_and_clusters(mode):
    fake = FakeHokuyo(rate=40.0, beams=1081)
    fake.record = True
    opts = DriverOptions(intensities=mode == "ME", two_char=mode == "MS", cluster=3 if mode == "cluster" else 1,
                         start_step=100 if mode == "cluster" else -1, end_step=999 if mode == "cluster" else -1)
    async with fake:
        client, scans = await collect_with_client(fake, connector("tcp", "127.0.0.1", fake.port), opts, 5)
    assert len(scans) >= 5
    cmd = next(c for c in fake.stats.commands if c[:2] in ("MD", "ME", "MS"))
    s = scans[-1]
    mm, inten = fake.sent[int(s.device_ns // 1_000_000)]
    if mode == "ME":
        assert cmd.startswith("ME")
        np.testing.assert_array_equal(s.intensities, inten.astype(np.float32))
    elif mode == "MS":
        assert cmd.startswith("MS") and mm.max() <= 4095  # 12-bit values
    else:
        assert cmd == "MD0100099903000"
        assert s.ranges.size == 300
        assert math.degrees(s.angle_min) == pytest.approx((101 - 540) * 0.25)  # middle of steps 100..102
        assert math.degrees(s.angle_increment) == pytest.approx(0.75)
    want = mm / 1000.0
    want[(mm < 23) | (mm > 60000)] = np.nan
    np.testing.assert_array_equal(s.ranges, want.astype(np.float32))


async def test_serial_device_on_a_pseudo_terminal():
    fake = FakeHokuyo(rate=40.0, beams=1081)
    fake.record = True
    path = fake.open_pty()
    try:
        client, scans = await collect_with_client(fake, connector("serial", path=path), DriverOptions(), 10)
    finally:
        await fake.stop()
    assert len(scans) >= 10 and client.stats.damaged == 0
    assert fake.stats.commands[-1] == "QT"  # stopped politely
    s = scans[-1]
    mm, _ = fake.sent[int(s.device_ns // 1_000_000)]
    assert s.ranges.size == 1081 and np.nanmax(np.abs(s.ranges - mm / 1000.0)) < 1e-6
