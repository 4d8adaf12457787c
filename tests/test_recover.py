"""`peopleflow recover`: truncated captures become valid indexed files; a SIGKILLed recorder loses
at most about one flush interval."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import time

import pytest
from mcap.reader import make_reader

from busutil import PEOPLEFLOW, free_port, isolated_env, unique_site_name
from peopleflow import graph, messages
from peopleflow.bus import Bus, Keys
from peopleflow.config import load_site
from peopleflow.io.capture import CaptureReader
from peopleflow.io.mcap_writer import CaptureWriter, bus_channel
from peopleflow.io.recover import is_indexed, recover
from recorder_util import scan_payloads, start_recorder, write_site

T0 = 1_800_000_000_000_000_000
KEY = Keys("hall").scan("sick")


def indexed_messages(path) -> list[tuple[str, bytes, int, int, int]]:
    with open(path, "rb") as fh:
        rd = make_reader(fh)
        assert rd.get_summary() is not None
        return [(c.topic, m.data, m.log_time, m.publish_time, m.sequence) for _s, c, m in rd.iter_messages()]


def write_capture(folder, n=600, chunk=60_000):
    """A capture with attachments, metadata and two channels; returns the file and what was written."""
    pays = scan_payloads("sick", n)
    status = messages.encode(messages.make("status", "fusion", 0, 5, service="fusion", state="running"))
    written = []
    w = CaptureWriter(folder, chunk_size=chunk, attachments=[("site.toml", "application/toml", b"[site]\n")])
    for i, p in enumerate(pays):
        w.write(KEY, p, T0 + i, 1000 + i, bus_channel(KEY, "scan"), sequence=i)
        written.append((KEY, p, T0 + i, 1000 + i, i))
        if i % 50 == 0:
            k = "pf/hall/status/fusion"
            w.write(k, status, T0 + i, 5, bus_channel(k, "status"))
            written.append((k, status, T0 + i, 5, 0))
    w.close()
    return folder / "capture.mcap", written


def test_a_complete_file_recovers_to_the_same_messages(tmp_path):
    path, written = write_capture(tmp_path / "cap")
    res = recover(path, tmp_path / "fixed.mcap")
    assert not res.truncated and res.messages == len(written)
    assert res.attachments == 1 and res.metadata == 1
    assert indexed_messages(tmp_path / "fixed.mcap") == written
    with open(tmp_path / "fixed.mcap", "rb") as fh:
        rd = make_reader(fh)
        schemas = {s.name: s for s in rd.get_summary().schemas.values()}
        assert schemas["scan"].data.decode() == messages.schema("scan").text
        assert [a.name for a in rd.iter_attachments()] == ["site.toml"]


@pytest.mark.parametrize("fraction", [0.999, 0.75, 0.5, 0.1])
def test_a_cut_file_recovers_every_message_of_its_complete_chunks(tmp_path, fraction):
    path, written = write_capture(tmp_path / "cap")
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    assert not is_indexed(cut)
    res = recover(cut, tmp_path / "fixed.mcap")
    got = indexed_messages(tmp_path / "fixed.mcap")
    assert is_indexed(tmp_path / "fixed.mcap")
    assert got == written[: len(got)]  # a prefix, nothing reordered or altered
    assert res.messages == len(got)
    # at most the cut chunk is lost (chunks are ~60 kB: ~14 scans)
    kept_fraction = len(got) / len(written)
    assert kept_fraction >= fraction - 0.05 or fraction > 0.99
    if fraction < 0.99:
        assert res.truncated


def test_a_corrupt_chunk_in_the_middle_is_skipped(tmp_path):
    path, written = write_capture(tmp_path / "cap", chunk=200_000)
    data = bytearray(path.read_bytes())
    rd = CaptureReader(path)
    list(rd)
    # flip bytes well inside the file: one chunk's compressed data
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    res = recover(bad, tmp_path / "fixed.mcap")
    got = indexed_messages(tmp_path / "fixed.mcap")
    assert res.corrupt_chunks == 1
    assert 0 < len(got) < len(written)
    assert set(got) <= set(written)
    assert got == sorted(got, key=lambda m: m[2])


def test_cli_in_place_keeps_the_damaged_original(tmp_path):
    path, written = write_capture(tmp_path / "cap")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    res = subprocess.run([PEOPLEFLOW, "recover", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    n = len(indexed_messages(path))
    assert f"saved {n} messages" in res.stdout
    assert (tmp_path / "cap" / "capture.mcap.damaged").read_bytes() == data[: len(data) // 2]
    again = subprocess.run([PEOPLEFLOW, "recover", str(path)], capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "nothing to recover" in again.stdout


def test_cli_errors_are_one_line_and_status_2(tmp_path):
    missing = subprocess.run([PEOPLEFLOW, "recover", str(tmp_path / "nope.mcap")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all")
    res = subprocess.run([PEOPLEFLOW, "recover", str(junk), "--out", str(tmp_path / "o.mcap")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "not an MCAP file" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


async def test_sigkilled_recorder_loses_at_most_about_one_flush_interval(tmp_path, monkeypatch):
    flush_s = 0.5
    name = unique_site_name("kill")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("PEOPLEFLOW_BUS", endpoint)
    # Chunks far bigger than 3 s of scans: only the flush timer puts data on disk.
    site_path = write_site(tmp_path, name, recorder=f"flush_s = {flush_s}\nchunk_mb = 64")
    site = load_site(site_path)
    out = tmp_path / "out"
    pays = scan_payloads("sick", 5000)
    async with Bus(site, "test", listen=True) as bus:
        flows = bus.subscribe(bus.keys.flow("recorder"))
        proc = start_recorder(site_path, out, isolated_env(endpoint), fast=False)
        try:
            assert not await bus.wait_for_services(["recorder"], timeout=30), "recorder never came up"
            pub = bus.publisher(bus.keys.scan("sick"))
            stream = graph.scan_stream("sick")
            acks: list[tuple[float, int]] = []  # (time, seq the recorder had taken by then)

            def read_acks():
                for _k, p in flows.drain_nowait():
                    seq = messages.decode(p)["acked"].get(stream)
                    if seq is not None:
                        acks.append((time.monotonic(), seq))

            t_start = time.monotonic()
            sent = 0
            while time.monotonic() - t_start < 3.0:  # ~500 scans a second for 3 s
                for _ in range(5):
                    pub.put_bytes(pays[sent])
                    sent += 1
                await asyncio.sleep(0.01)
                read_acks()
            t_kill = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == -signal.SIGKILL
    # Everything the recorder had taken one flush interval (plus scheduling slack) before the kill.
    must_have = max((seq for t, seq in acks if t <= t_kill - flush_s - 0.25), default=-1)
    assert must_have > 200, f"recorder too slow to test: {acks[-3:]}"

    capture = out / "capture.mcap"
    assert not is_indexed(capture)
    fixed = tmp_path / "fixed.mcap"
    res = subprocess.run([PEOPLEFLOW, "recover", str(capture), "--out", str(fixed)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert is_indexed(fixed)
    got = indexed_messages(fixed)
    assert f"saved {len(got)} messages" in res.stdout
    scans = [messages.decode(data) for topic, data, *_ in got if topic == bus.keys.scan("sick")]
    seqs = [m["seq"] for m in scans]
    assert seqs == list(range(len(seqs))), "scans lost or reordered inside the recovered part"
    assert len(seqs) - 1 >= must_have, f"lost more than a flush interval: have {len(seqs)}, needed {must_have + 1}"
    assert len(seqs) <= sent
    assert [d for t, d, *_ in got if t == bus.keys.scan("sick")] == pays[: len(seqs)]  # bytes as published


def test_cli_repairs_the_damaged_files_of_a_capture_folder(tmp_path):
    folder = tmp_path / "cap"
    pays = scan_payloads("sick", 400)
    w = CaptureWriter(folder, rotate_s=1.0, chunk_size=20_000)
    for i, p in enumerate(pays):
        w.write(KEY, p, T0 + i * 10_000_000, 0, bus_channel(KEY, "scan"))  # 4 s: 4 files
    w.flush()
    w.abandon()  # the last file is left open, as after a kill
    files = sorted(folder.glob("capture*.mcap"))
    assert len(files) == 4 and not is_indexed(folder / "capture-0003.mcap")
    res = subprocess.run([PEOPLEFLOW, "recover", str(folder)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("nothing to recover") == 3 and "saved 100 messages" in res.stdout
    from peopleflow.io.capture import iter_raw

    assert all(is_indexed(f) for f in folder.glob("capture*.mcap"))
    assert [m.data for m in iter_raw(folder)] == pays
