"""The disk fills during a live run: the recorder stops writing and says so, the graph goes on,
and when space returns the recorder writes again, in a new capture file; the run ends cleanly.

Real processes on the real bus, the output folder on a small tmpfs (needs root to mount;
skipped with the reason otherwise)."""

from __future__ import annotations

import asyncio
import errno
import os
import re
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from busutil import run_live_driven, simulated_hall
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.io.capture import read_capture
from peopleflow.io.csv_outputs import TABLES
from peopleflow.io.mcap_writer import capture_set
from peopleflow.io.recover import is_indexed

SECONDS = 40.0


def small_disk(path: Path, size: str = "48m") -> None:
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}); needs root")


def fill(filler: Path) -> int:
    """Write until the disk is full; the bytes written."""
    block = b"\0" * (1 << 20)
    n = 0
    with open(filler, "wb", buffering=0) as fh:
        while True:
            try:
                n += fh.write(block)
            except OSError as e:
                if e.errno != errno.ENOSPC:
                    raise
                break
        try:  # the last few bytes too, so the next write of the recorder fails
            while fh.write(b"\0" * 4096):
                n += 4096
        except OSError:
            pass
    return n


async def fill_and_free(site, endpoint: str, disk: Path, proc: subprocess.Popen) -> list[tuple[float, str, str]]:
    """Fill the disk once the recorder writes, free it once the recorder says it stopped; the
    recorder's (time, state, message) as seen on the bus until the run ends."""
    os.environ["PEOPLEFLOW_BUS"] = endpoint
    seen: list[tuple[float, str, str]] = []
    filler = disk / "filler"
    filled = freed = False
    try:
        async with Bus(site, "test-watch") as bus:
            sub = bus.subscribe(bus.keys.status("*"))
            reference = site.reference.id
            scans = 0
            async with asyncio.timeout(SECONDS + 90):
                while proc.poll() is None:
                    for _key, msg in await _next(sub):
                        if msg["service"] == reference:
                            scans = msg["counters"].get("scans", scans)
                        if msg["service"] != "recorder":
                            continue
                        state, message = msg["state"], msg.get("message", "")
                        seen.append((time.time(), state, message))
                        if not filled and state == "running" and scans > 250:  # a few seconds of data recorded
                            fill(filler)
                            filled = True
                        elif filled and not freed and state == "degraded":
                            await asyncio.sleep(2.0)  # paused a while: messages go unrecorded
                            filler.unlink()
                            freed = True
    finally:
        del os.environ["PEOPLEFLOW_BUS"]
    return seen


async def _next(sub) -> list:
    """The status messages that came within about a second (the loop also checks the run is alive)."""
    for _ in range(20):
        batch = sub.drain_nowait()
        if batch:
            return [(k, messages.decode(p)) for k, p in batch]
        await asyncio.sleep(0.05)
    return []


@pytest.mark.slow
def test_a_full_disk_pauses_the_recorder_and_it_resumes_when_space_returns(tmp_path):
    disk = tmp_path / "small"
    small_disk(disk)
    try:
        site_path = simulated_hall(tmp_path / "sim", SECONDS, "full", extra="\n[recorder]\nchunk_mb = 0.25\n")
        site = load_site(site_path)
        out = disk / "out"
        seen, rc, err = run_live_driven(site_path, out, tmp_path / "run.stderr",
                                        lambda endpoint, proc: fill_and_free(site, endpoint, disk, proc), wait_s=60)
        print("\n".join(line for line in err.splitlines() if "recorder" in line))
        states = [s for _t, s, _m in seen]
        assert "degraded" in states, f"the recorder never said it stopped writing: {sorted(set(states))}\n{err[-3000:]}"
        paused = [m for _t, s, m in seen if s == "degraded"]
        assert all("No space left on device" in m and "not recording" in m for m in paused), paused[:3]
        after = states[states.index("degraded"):]
        assert "running" in after, f"the recorder did not resume when space returned: {after[-5:]}\n{err[-3000:]}"
        assert rc == 0, err[-3000:]
        assert "Traceback" not in err, err[-3000:]
        assert err.count("recording paused") == 1, err[-3000:]  # one line on stderr
        assert "recording resumed" in err
        m = re.search(r"recorder: .*; (\d+) messages not recorded", err)
        assert m and int(m.group(1)) > 0, f"the summary says how much was not recorded:\n{err[-3000:]}"
        assert re.search(r"recorder +done .*not_recorded=\d+", err), err[-2000:]
        # the capture set is whole and readable, and the CSVs match it
        files = capture_set(out)
        assert len(files) >= 2 and all(is_indexed(f) for f in files), [(f.name, is_indexed(f)) for f in files]
        want: dict[str, list[str]] = {name: [] for name, *_ in TABLES.values()}
        scans = Counter()
        for topic, msg, _log in read_capture(out, report=None):
            if msg.get("kind") in TABLES:
                name, _h, _mobile, rows = TABLES[msg["kind"]]
                want[name] += rows(msg, site.reference.mobile)
            elif msg.get("kind") == "scan":
                scans[(topic, msg["seq"])] += 1
        for name, rows in want.items():
            assert (out / name).read_text().splitlines()[1:] == rows, f"{name} does not match the capture"
        assert max(scans.values()) == 1
        lines = sum(1 for line in site.reference.path.open() if line.strip())
        sick = sorted(seq for (topic, seq) in scans if topic.endswith(f"/{site.reference.id}/scan"))
        assert sick[0] == 0 and sick[-1] == lines - 1, "recorded from the start, and again to the end"
        assert len(sick) < lines, "a gap: the scans of the pause were not recorded"
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False, capture_output=True)
