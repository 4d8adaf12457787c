"""Compact captures (`[recorder] compact = true`, io/scan_layout.py): integer millimetres,
delta coded, stored only where that is lossless, read back bit for bit; old captures read as
before; Foxglove scans derived at export time."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from types import SimpleNamespace

import fastjsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from busutil import PEOPLEFLOW, free_port, isolated_env, simulated_hall
from peopleflow import messages
from peopleflow.bus import Keys
from peopleflow.config import load_site
from peopleflow.io import scan_layout as sl
from peopleflow.io.capture import iter_raw, read_capture, read_sensor_scans
from recorder_util import write_site

REPO = Path(__file__).resolve().parents[1]
T0 = 1_375_192_800_000_000_000


def mm_scan(beams: int = 1081, seed: int = 0, nan_share: float = 0.1) -> np.ndarray:
    """float32 ranges as the SICK reader makes them: whole millimetres / 1000, NaN = no return."""
    rng = np.random.default_rng(seed)
    mm = rng.integers(50, 30_000, beams)
    r = mm.astype(np.float32) / np.float32(1000.0)
    r[rng.random(beams) < nan_share] = np.nan
    return r


def scan_msg(ranges: np.ndarray, seq: int = 0, **extra) -> dict:
    return messages.make("scan", "sick", seq, T0 + seq * 40_000_000, sensor="sick", angle_min=-2.356194490192345,
                         angle_increment=0.004363323129985824, range_min=0.05, range_max=20.0, scan_time=0.04,
                         ranges=messages.f32_bytes(ranges), **extra)


# --- the layout ---


def test_round_trip_is_bit_exact_with_nan():
    for seed in range(5):
        r = mm_scan(seed=seed)
        layout, data = sl.encode_ranges(r)
        assert layout == sl.LAYOUT16 and len(data) == 2 * r.size
        back = sl.decode_ranges(layout, data)
        assert back.dtype == np.float32 and back.tobytes() == r.tobytes()
    empty = sl.encode_ranges(np.zeros(0, np.float32))
    assert empty == (sl.LAYOUT16, b"") and sl.decode_ranges(*empty).size == 0


def test_every_millimetre_below_the_limit_is_found_back():
    """float32(m) / 1000 (the SICK reader) is float64 m / 1000 rounded to float32 (the Hokuyo
    driver) for every m the layout holds, and each one codes to m and back."""
    m = np.arange(1, sl.MAX_MM + 1, dtype=np.int64)
    r32 = m.astype(np.float32) / np.float32(1000.0)
    assert np.array_equal(r32, (m / 1000.0).astype(np.float32))
    mm = sl.mm_of_ranges(r32)
    assert mm is not None and np.array_equal(mm, m)
    assert sl.ranges_of_mm(mm).tobytes() == r32.tobytes()


@pytest.mark.parametrize("value", [1.2345678, np.inf, -np.inf, -1.0, 0.0, -0.0, 0.0004, 2000.0])
def test_a_value_that_is_not_whole_millimetres_keeps_the_scan_float32(value):
    r = mm_scan()
    r[17] = np.float32(value)
    assert sl.encode_ranges(r) is None
    msg = scan_msg(r)
    payload = messages.encode(msg)
    assert sl.compact_record(msg) is None and sl.compact_payload(payload, msg) is None


def test_only_numpys_nan_is_no_return():
    r = mm_scan()
    bits = r.view(np.uint32).copy()
    bits[3] = 0x7FC00001  # a NaN with another payload: not what 0 mm decodes to
    assert sl.encode_ranges(bits.view(np.float32)) is None


def test_big_jumps_take_the_32_bit_layout():
    r = mm_scan(nan_share=0.0)
    r[100], r[101], r[102] = np.float32(0.001), np.float32(100.0), np.nan  # +99.999 m, then back to 0 mm
    r[500] = np.float32(1048.575)  # the largest range held
    layout, data = sl.encode_ranges(r)
    assert layout == sl.LAYOUT32 and len(data) == 4 * r.size
    assert sl.decode_ranges(layout, data).tobytes() == r.tobytes()


def test_free_ranges_have_inf_for_no_return():
    r = mm_scan(beams=271, nan_share=0.0)
    r[::5] = np.inf
    layout, data = sl.encode_ranges(r, none=np.inf)
    assert sl.decode_ranges(layout, data, none=np.inf).tobytes() == r.tobytes()
    r[7] = np.nan  # NaN is not how free space says "no return": kept as it is
    assert sl.encode_ranges(r, none=np.inf) is None


def test_bad_records_are_message_errors():
    with pytest.raises(messages.MessageError, match="unknown layout"):
        sl.decode_ranges("mm-delta12", b"\0\0")
    with pytest.raises(messages.MessageError, match="whole number"):
        sl.decode_ranges(sl.LAYOUT16, b"\0\0\0")


def test_the_compact_record_keeps_the_map_and_expands_to_the_payload_byte_for_byte():
    inten = np.arange(1081, dtype=np.float32) * np.float32(0.5)
    msg = scan_msg(mm_scan(), intensities=messages.f32_bytes(inten))
    payload = messages.encode(msg)
    rec = sl.compact_record(msg)
    keys = list(msg)
    i = keys.index("ranges")
    assert list(rec) == keys[:i] + ["ranges_mm", "layout"] + keys[i + 1:]
    assert rec["intensities"] == msg["intensities"]  # intensities stay float32
    stored = sl.compact_payload(payload, msg)
    assert len(stored) <= len(payload) - 2 * 1081 + 32  # float32 ranges -> 16-bit codes (+ the layout)
    assert sl.expand_payload(stored) == payload
    assert sl.expand_record(messages.decode(stored, check=False)) == msg
    # another encoder's bytes (float32 floats) are not what msgspec writes back: kept as received
    foreign = msgpack.packb(msg, use_bin_type=True, use_single_float=True)
    assert sl.compact_payload(foreign, messages.decode(foreign, check=False)) is None
    # a message without a coded field, or of another kind, is left alone
    assert sl.expand_payload(b"\xc1 not msgpack") == b"\xc1 not msgpack"
    status = messages.make("status", "x", 0, T0, service="x", state="running", counters={})
    assert sl.compact_record(status) is None and sl.expand_record(status) is status


# --- schemas ---


def test_capture_schemas_are_the_bus_kinds_with_either_form():
    scan = json.loads(messages.schema("scan").text)
    compact = json.loads(sl.compact_schema_text("scan_compact"))
    assert compact["properties"] == scan["properties"]  # one definition of each field
    assert "ranges" in scan["required"] and set(compact["required"]) == set(scan["required"]) - {"ranges"}
    dets = json.loads(messages.schema("detections").text)
    dcompact = json.loads(sl.compact_schema_text("detections_compact"))
    assert {k: v for k, v in dcompact["properties"].items() if k in dets["properties"]} == dets["properties"]
    assert dcompact["required"] == dets["required"]
    # capture schemas are no bus kinds (tests/test_wheel.py: kinds are schemas/*.json)
    assert "scan_compact" not in messages.kinds() and "detections_compact" not in messages.kinds()
    validate = fastjsonschema.compile(compact)
    msg = scan_msg(mm_scan())
    rec = sl.compact_record(msg)
    for ok in (msg, rec):
        validate({k: ("" if isinstance(v, bytes) else v) for k, v in ok.items()})
    for bad in ({k: v for k, v in msg.items() if k != "ranges"}, dict(rec, ranges=msg["ranges"])):
        with pytest.raises(fastjsonschema.JsonSchemaException):
            validate({k: ("" if isinstance(v, bytes) else v) for k, v in bad.items()})
    with pytest.raises(messages.MessageError):  # on the bus, ranges stays required
        messages.validate(rec)


# --- the recorder, without a bus ---


def recorder_for(tmp_path: Path, recorder_toml: str):
    from peopleflow.services.recorder import Recorder

    site = load_site(write_site(tmp_path, "compactsite", sensors=("sick",), recorder=recorder_toml))
    ctx = SimpleNamespace(site=site, options=SimpleNamespace(fast=True, extra={}, graph="full"), keys=Keys(site.name),
                          count=lambda *a: None, consumed=lambda *a: None, flush_acks=lambda: None, counters={},
                          report=lambda line: None)
    out = tmp_path / "out"
    out.mkdir()
    return Recorder(ctx, out), ctx, out


def sample_batch(keys: Keys) -> list[tuple[str, bytes]]:
    free = mm_scan(beams=271, seed=9, nan_share=0.0)
    free[::4] = np.inf
    dets = messages.make("detections", "fusion", 0, T0, frame=0, scan_seqs={"sick": 1},
                         detections=[{"x": 1.5, "y": -2.0, "score": 0.9}],
                         points=messages.points_bytes(np.array([[1.5, -2.0]])),
                         free=[dict(sensor="sick", x=0.0, y=0.0, yaw=0.0, angle_min=-2.35, angle_increment=0.017, bins=271)],
                         free_ranges=messages.f32_bytes(free))
    odd = mm_scan(seed=3)
    odd[5] = np.float32(1.2345678)
    msgs = [scan_msg(mm_scan(seed=1), 0), scan_msg(odd, 1), scan_msg(mm_scan(seed=2), 2)]
    return [(keys.scan("sick"), messages.encode(m)) for m in msgs] + [(keys.detections, messages.encode(dets))]


def test_a_compact_recorder_stores_what_is_lossless_and_readers_give_back_what_was_published(tmp_path):
    rec, ctx, out = recorder_for(tmp_path, "compact = true")
    batch = sample_batch(ctx.keys)
    rec.handle(batch)
    rec.close()
    assert rec.coded == {"scan": [2, 1], "detections": [1, 0]}
    assert ctx.counters["compact_scans"] == 2 and ctx.counters["float32_scans"] == 1
    with (out / "capture.mcap").open("rb") as f:
        reader = make_reader(f)
        stored = {}
        for schema, ch, m in reader.iter_messages():
            stored.setdefault(ch.topic, (schema.name if schema else "", []))[1].append(m.data)
    scan_schema, scans = stored[ctx.keys.scan("sick")]
    assert scan_schema == "scan_compact" and stored[ctx.keys.detections][0] == "detections_compact"
    decoded = [messages.decode(p, check=False) for p in scans]
    assert ["ranges_mm" in d for d in decoded] == [True, False, True]  # the odd scan as received
    assert scans[1] == batch[1][1]
    assert sum(map(len, scans)) < 0.75 * sum(len(p) for _k, p in batch[:3])
    # readers: the payloads as published, byte for byte; decoded messages equal to them
    assert [m.data for m in iter_raw(out, report=None) if m.topic.startswith("pf/")] == [p for _k, p in batch]
    got = [msg for _t, msg, _l in read_capture(out, kinds=["scan", "detections"], check=True, report=None)]
    assert got == [messages.decode(p) for _k, p in batch]
    scans_back = list(read_sensor_scans(out, "sick", report=None))
    assert [s.ranges.tobytes() for s in scans_back] == [messages.decode(p)["ranges"] for _k, p in batch[:3]]
    # `peopleflow inspect` counts a compact channel's scans as any other's
    from peopleflow.commands.inspect import inspect_capture

    found = inspect_capture(out, None)
    assert not found.errors and [(r.topic, r.stats.scans, r.stats.beams) for r in found.rows] == [
        (ctx.keys.scan("sick"), 3, 1081)]


def test_the_default_recorder_keeps_the_contract_and_mirrors_no_scans(tmp_path):
    rec, ctx, out = recorder_for(tmp_path, "")
    batch = sample_batch(ctx.keys)
    tracks = messages.make("tracks", "tracking", 0, T0, frame=0, tracks=[
        {"id": 3, "x": 1.5, "y": -2.0, "vx": 0.5, "vy": 0.0, "heading": 0.25, "state": "walk"}], ended=[])
    batch.append((ctx.keys.tracks, messages.encode(tracks)))
    rec.handle(batch)
    rec.close()
    with (out / "capture.mcap").open("rb") as f:
        by_topic = {}
        for schema, ch, m in make_reader(f).iter_messages():
            by_topic.setdefault(ch.topic, (schema.name if schema else "", []))[1].append(m.data)
    assert by_topic[ctx.keys.scan("sick")] == ("scan", [p for _k, p in batch[:3]])  # as published
    assert by_topic[ctx.keys.detections][0] == "detections"
    assert not any(t.startswith("foxglove/scan/") for t in by_topic)  # foxglove_scan_hz = 0
    assert "foxglove/tf" in by_topic and "foxglove/people" in by_topic


def test_a_positive_foxglove_scan_hz_mirrors_scans_again(tmp_path):
    rec, ctx, out = recorder_for(tmp_path, "foxglove_scan_hz = 5")
    rec.handle(sample_batch(ctx.keys))
    rec.close()
    with (out / "capture.mcap").open("rb") as f:
        topics = [ch.topic for _s, ch, _m in make_reader(f).iter_messages()]
    assert topics.count("foxglove/scan/sick") == 1  # three scans 40 ms apart, at most 5 a second


# --- end to end: run --fast, replay, export ---


def run(site: Path, out: Path) -> subprocess.CompletedProcess:
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    r = subprocess.run([PEOPLEFLOW, "run", str(site), "--out", str(out), "--fast"], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def two_captures(tmp_path_factory) -> tuple[Path, Path, Path]:
    """The same simulated hall recorded by the default recorder and by a compact one."""
    folder = tmp_path_factory.mktemp("compact")
    site = simulated_hall(folder / "sim", 12.0, prefix="cc")
    compact_site = site.with_name("compact.toml")
    compact_site.write_text(site.read_text() + "\n[recorder]\ncompact = true\n")
    run(site, folder / "default")
    r = run(compact_site, folder / "compact")
    assert "float32_scans=0" in r.stderr, r.stderr[-2000:]  # simulated logs are whole millimetres
    return site, folder / "default", folder / "compact"


@pytest.mark.slow
def test_a_compact_capture_reads_back_the_default_captures_scans(two_captures):
    site, default, compact = two_captures
    assert (compact / "capture.mcap").stat().st_size < 0.6 * (default / "capture.mcap").stat().st_size
    for s in load_site(site).sensors:
        a = list(read_sensor_scans(default, s.id, report=None))
        b = list(read_sensor_scans(compact, s.id, report=None))
        assert a and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert (x.stamp_ns, x.angle_min, x.angle_increment, x.range_max) == (y.stamp_ns, y.angle_min,
                                                                                 y.angle_increment, y.range_max)
            assert x.ranges.tobytes() == y.ranges.tobytes()
    assert (compact / "tracks.csv").read_bytes() == (default / "tracks.csv").read_bytes()


@pytest.mark.slow
def test_a_compact_capture_replays_into_the_graph_with_the_same_tracks(two_captures, tmp_path):
    site, default, compact = two_captures
    text = site.read_text()
    for s in load_site(site).sensors:
        _, _, rel = s.source.partition(":")
        text = text.replace(f'source = "file:{rel}"', f'source = "mcap:{compact / "capture.mcap"}"')
    assert text.count('source = "mcap:') == 2
    replay = tmp_path / "replay.toml"
    replay.write_text(text)
    run(replay, tmp_path / "replayed")
    assert (tmp_path / "replayed" / "tracks.csv").read_bytes() == (default / "tracks.csv").read_bytes()
    # what the replayer put on the bus: the normal float32 scan messages, ranges bit for bit
    for s in load_site(site).sensors:
        on_bus = [messages.decode(m.data) for m in iter_raw(tmp_path / "replayed", report=None)
                  if m.topic.endswith(f"/{s.id}/scan")]
        first = list(read_sensor_scans(default, s.id, report=None))
        assert [m["ranges"] for m in on_bus] == [x.ranges.tobytes() for x in first]


@pytest.mark.slow
def test_export_foxglove_writes_every_scan_as_a_laser_scan(two_captures, tmp_path):
    site, default, compact = two_captures
    want = {s.id: list(read_sensor_scans(default, s.id, report=None)) for s in load_site(site).sensors}
    for capture in (default, compact):  # an old-style capture and a compact one alike
        out = tmp_path / f"{capture.name}-foxglove.mcap"
        r = subprocess.run([PEOPLEFLOW, "export", str(capture), "--foxglove", str(out)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        from peopleflow.io.foxglove import LASER_SCAN_SCHEMA

        check = fastjsonschema.compile(LASER_SCAN_SCHEMA)
        got: dict[str, list] = {}
        topics = set()
        with out.open("rb") as f:
            reader = make_reader(f)
            for schema, ch, m in reader.iter_messages():
                topics.add((ch.topic, schema.name))
                if schema.name == "foxglove.LaserScan":
                    got.setdefault(ch.topic, []).append(json.loads(m.data))
        assert {("foxglove/tf", "foxglove.FrameTransform"), ("foxglove/people", "foxglove.SceneUpdate")} <= topics
        for sensor, scans in want.items():
            mirrored = got[f"foxglove/scan/{sensor}"]
            assert len(mirrored) == len(scans)
            check(mirrored[0])
            mm = np.rint(np.nan_to_num(scans[-1].ranges, nan=0.0) * 1000).astype(int)
            assert np.array_equal(np.rint(np.array(mirrored[-1]["ranges"]) * 1000).astype(int), mm)


def test_export_needs_something_to_write(tmp_path):
    rec, ctx, out = recorder_for(tmp_path, "")
    rec.handle(sample_batch(ctx.keys))
    rec.close()
    r = subprocess.run([PEOPLEFLOW, "export", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--foxglove" in r.stderr, r.stderr
    r = subprocess.run([PEOPLEFLOW, "export", str(out), "--foxglove", str(out / "capture.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "capture being read" in r.stderr, r.stderr
