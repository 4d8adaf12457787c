"""SICK LMS1xx driver: CoLa-A / CoLa-B codec, the real LMS111 capture served by a fake sensor
and received over the bus, and recovery from faults."""

from __future__ import annotations

import asyncio
import json
import math
import struct

import numpy as np
import pytest

from conftest import shared_data_path
from driverutil import assert_stream_sane, driver_running, site_for
from peopleflow.drivers import sick_cola as cola
from peopleflow.fake_sensors.sick import FakeSick

CAPTURE = "sick/20210302_lms111.pcapng.json"

# Bus and socket tests: fail with a traceback rather than hang a CI run.
pytestmark = pytest.mark.timeout(120)


def capture_path():
    return shared_data_path() / CAPTURE


def independent_scans(path) -> list[dict]:
    """The capture's scan telegrams decoded with plain struct code, independently of the driver."""
    out = []
    for pkt in json.loads(path.read_text()):
        b = bytes.fromhex(pkt["_source"]["layers"]["tcp"]["tcp.payload"].replace(":", ""))
        if b[:4] != b"\x02\x02\x02\x02" or b[8:24] != b"sSN LMDscandata ":
            continue
        (length,) = struct.unpack(">I", b[4:8])
        assert len(b) == 8 + length + 1, "one whole telegram per packet in this capture"
        p = b[8 : 8 + length]
        t_scan, t_tx = struct.unpack_from(">II", p, 30)
        (n_enc,) = struct.unpack_from(">H", p, 52)
        o = 54 + 6 * n_enc
        (n16,) = struct.unpack_from(">H", p, o)
        assert n16 >= 1 and p[o + 2 : o + 7] == b"DIST1"
        scale, offset, start, step, n = struct.unpack_from(">ffiHH", p, o + 7)
        mm = np.array(struct.unpack_from(f">{n}H", p, o + 23), dtype=np.float64)
        ranges = (mm * scale + offset) / 1000.0
        ranges[mm == 0] = np.nan
        out.append({"t_scan_us": t_scan, "t_tx_us": t_tx, "start": start, "step": step, "ranges": ranges})
    return out


# ------------------------------------------------------------------ codec


def test_capture_decodes_with_every_field():
    ref = independent_scans(capture_path())
    assert len(ref) == 175
    replies, scans = __import__("peopleflow.fake_sensors.sick", fromlist=["load_capture"]).load_capture(capture_path())
    assert len(scans) == 175 and ("sAN", "SetAccessMode") in replies
    t = cola.decode_scandata(scans[0], binary=True)
    assert (t.version, t.device_number, t.serial_number) == (1, 1, 0x0114097A)
    assert t.time_since_startup_us == ref[0]["t_scan_us"] and t.time_of_transmission_us == ref[0]["t_tx_us"]
    assert t.scan_frequency_hz == 50.0 and t.encoders == [] and t.rssi1 is None
    assert t.timestamp is not None and t.timestamp[0] == 1970 and t.trailer_ok
    d = t.dist1
    assert (d.start_angle, d.step, len(d.values)) == (-450000, 5000, 541)
    # SICK's -45 deg start is -135 deg in the sensor frame; 0.5 deg steps counter-clockwise.
    assert math.degrees(d.angle_min) == pytest.approx(-135.0)
    assert math.degrees(d.angle_increment) == pytest.approx(0.5)
    np.testing.assert_array_equal(t.ranges_m(), ref[0]["ranges"].astype(np.float32))


def test_encoders_shift_the_later_fields_and_rssi_is_read():
    t = cola.ScanTelegram(
        encoders=[(123456, -7), (42, 3)],
        channels16=[cola.Channel("DIST1", 2.0, 0.0, -450000, 2500, np.array([0, 100, 2000, 65535], np.uint16))],
        channels8=[cola.Channel("RSSI1", 1.0, 0.0, -450000, 2500, np.array([0, 10, 200, 255], np.uint8), 8)],
        device_name="front", timestamp=(2024, 5, 6, 7, 8, 9, 123456),
    )
    for binary in (True, False):
        got = cola.decode_scandata(cola.encode_scandata(t, binary), binary)
        assert got.encoders == [(123456, -7), (42, 3)]
        np.testing.assert_allclose(got.ranges_m(), [np.nan, 0.2, 4.0, 131.07], rtol=1e-7)
        np.testing.assert_array_equal(got.intensities(), [0, 10, 200, 255])
        assert got.device_name == "front" and got.timestamp == (2024, 5, 6, 7, 8, 9, 123456)
        assert math.degrees(got.dist1.angle_increment) == pytest.approx(0.25)


def test_cola_a_parses_a_device_style_telegram():
    text = ("sSN LMDscandata 1 1 89A27F 0 0 343 347 27477BA9 2747813B 0 0 7 0 0 1388 168 0 1 DIST1 "
            "3F800000 00000000 FFF92230 1388 5 AB 0 1F4 FFFF 2 0 0 0 0 0 0")
    t = cola.decode_scandata(text.encode(), binary=False)
    assert (t.scan_counter, t.telegram_counter, t.outputs) == (0x347, 0x343, (7, 0))
    assert math.degrees(t.dist1.angle_min) == pytest.approx(-135.0)
    np.testing.assert_allclose(t.ranges_m(), [0.171, np.nan, 0.5, 65.535, 0.002], rtol=1e-6)
    with pytest.raises(cola.ColaError):
        cola.decode_scandata(text.rsplit(" FFFF", 1)[0].encode(), binary=False)  # cut short


@pytest.mark.parametrize("binary", [True, False])
def test_framer_resynchronises_after_garbage_truncation_and_bad_checksum(binary):
    t = cola.ScanTelegram(channels16=[cola.Channel("DIST1", 1.0, 0.0, -450000, 5000,
                                                   np.arange(1, 542, dtype=np.uint16))])
    good = cola.frame(cola.encode_scandata(t, binary), binary)
    bad_sum = good[:-1] + bytes([good[-1] ^ 0xFF])
    stream = (b"\x00\x17garbage\x02\x02" + good + good[: len(good) // 2] + good
              + (bad_sum if binary else b"") + b"\x03\xff" + good)
    fr = cola.make_framer(binary)
    got = []
    for i in range(0, len(stream), 37):  # arbitrary chunking
        fr.feed(stream[i : i + 37])
        got += list(fr.frames())
    assert len(got) == 3 and all(cola.decode_scandata(g, binary).scan_counter == 0 for g in got)
    assert fr.damaged == (2 if binary else 1)  # the cut telegram (and the bad checksum)
    assert fr.garbage_bytes > 0


# ------------------------------------------------------------------ over the bus


@pytest.mark.realdata
@pytest.mark.parametrize("protocol", ["cola-b", "cola-a"])
async def test_real_capture_every_scan_published_exactly(protocol):
    ref = independent_scans(capture_path())
    # CoLa-B: the recorded bytes at the recorded rate. CoLa-A: re-encoded, twice as fast.
    rate = 50.0 if protocol == "cola-b" else 100.0
    fake = FakeSick(protocol=protocol, rate=rate, replay=capture_path(), loop_replay=False)
    fake.streaming_allowed.clear()
    async with fake:
        site = site_for(f"tcp://127.0.0.1:{fake.port}", "sick_lms1xx", protocol)
        async with driver_running(site) as run:
            await run.wait_for(lambda: fake.stats.commands and "sEN LMDscandata" in fake.stats.commands,
                               10, "subscription")
            fake.streaming_allowed.set()
            await run.wait_for(lambda: len(run.scans) >= 175, 20, "175 scans")
            await asyncio.sleep(0.3)
        assert len(run.scans) == 175
        assert_stream_sane(run.scans)
        for msg, want in zip(run.scans, ref, strict=True):
            got = np.frombuffer(msg["ranges"], dtype="<f4")
            assert got.size == 541
            np.testing.assert_array_equal(np.isnan(got), np.isnan(want["ranges"]))
            np.testing.assert_allclose(got, want["ranges"].astype(np.float32), rtol=0, atol=0)
            assert msg["angle_min"] == pytest.approx(math.radians(want["start"] / 1e4 - 90.0))
            assert msg["angle_increment"] == pytest.approx(math.radians(want["step"] / 1e4))
            assert msg["device_stamp_ns"] == want["t_scan_us"] * 1000
            assert msg["sensor"] == "laser" and msg["scan_time"] == pytest.approx(0.02)
        c = run.counters
        assert c["scans"] == 175 and c["damaged"] == 0 and c["reconnects"] == 0
        if rate == 50.0:
            # Served at the recorded pace: stamps step with the device clock (~20 ms), whatever
            # the arrival jitter. The capture holds 3 retransmitted telegrams (equal device times).
            dev = np.diff([m["device_stamp_ns"] for m in run.scans])
            st = np.diff([m["stamp_ns"] for m in run.scans])
            ok = dev > 0
            assert np.median(np.abs(st[ok] - dev[ok])) < 3_000_000
        assert "offset_ms" in c and "jitter_ms" in c and "drift_ppm" in c


@pytest.mark.parametrize("protocol", ["cola-b", "cola-a"])
async def test_faults_are_counted_and_recovered_from(protocol):
    # The device's 32-bit microsecond clock wraps (every 71.6 min) 1.5 s into the test.
    fake = FakeSick(protocol=protocol, rate=50.0, beams=541, start_us=(1 << 32) - 1_500_000)
    async with fake:
        site = site_for(f"tcp://127.0.0.1:{fake.port}", "sick_lms1xx", protocol, {"stall_timeout_s": 0.5})
        async with driver_running(site) as run:
            await run.wait_for(lambda: len(run.scans) >= 10, 10, "first scans")
            for kind in ("garbage", "checksum", "truncate", "garbage", "disconnect", "stall"):
                n = len(run.scans)
                fake.inject(kind)
                await run.wait_for(lambda n=n: len(run.scans) >= n + 10, 10, f"scans after {kind}")
            # Quiesce: let the last telegrams arrive before comparing.
            fake.streaming_allowed.clear()
            await asyncio.sleep(0.4)
        c = run.counters
        assert_stream_sane(run.scans)
        sent = list(fake.stats.sent_ids)
        dev = np.array([m["device_stamp_ns"] for m in run.scans], dtype=np.int64)
        assert dev.max() > (1 << 32) * 1000 and np.all(np.diff(dev) > 0)  # continuous across the wrap
        got = [int(d // 1000) % (1 << 32) for d in dev]
        # Every intact scan the sensor sent arrived, once, in order; no damaged one was published.
        assert got == sent
        assert fake.stats.damaged_sent == 3  # checksum, truncate, disconnect (half a telegram)
        assert c["damaged"] >= 3 and c["reconnects"] >= 2 and c["stalls"] >= 1
        assert c["scans"] == len(run.scans)


@pytest.mark.parametrize("protocol", ["cola-b", "cola-a"])
async def test_configures_frequency_resolution_and_rssi_when_the_site_asks(protocol):
    from peopleflow.drivers.common import DriverOptions
    from peopleflow.drivers.sick import SickClient
    from peopleflow.drivers.transport import connector

    fake = FakeSick(protocol=protocol, rate=50.0, beams=541)
    scans = []
    opts = DriverOptions(scan_frequency_hz=25.0, resolution_deg=0.25, intensities=True)
    async with fake:
        client = SickClient(connector("tcp", "127.0.0.1", fake.port), scans.append, None, opts, protocol=protocol)
        stop = asyncio.Event()
        task = asyncio.ensure_future(client.run(stop))
        deadline = asyncio.get_running_loop().time() + 15.0
        while len(scans) < 3 and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.01)
        stop.set()
        await asyncio.wait_for(task, 5.0)
    assert len(scans) >= 3
    s = scans[-1]
    assert s.ranges.size == 1081 and math.degrees(s.angle_increment) == pytest.approx(0.25)
    assert math.degrees(s.angle_min) == pytest.approx(-135.0) and s.scan_time == pytest.approx(0.04)
    assert s.intensities is not None and s.intensities.size == 1081
    cmds = list(fake.stats.commands)
    assert cmds.index("sMN mLMPsetscancfg") < cmds.index("sEN LMDscandata")
    assert "sWN LMDscandatacfg" in cmds and client.stats.device.startswith("LMS1xx")
