"""A recorder killed during a live run: the capture set and the CSVs hold every message once.

Real processes on the real bus: `peopleflow run` of a simulated hall (live pace, not --fast),
the recorder SIGKILLed twice by the pid in its status message, the run then stopped with
SIGTERM. Whatever zenoh re-delivers to the restarted recorder (the reliable publishers'
recovery caches), no message may be recorded twice, the CSVs must hold no row twice and
match the capture row for row, and what is lost is bounded by the flush interval plus the
time each restart took.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from busutil import run_live_driven, simulated_hall
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.io.capture import iter_raw
from peopleflow.io.csv_outputs import TABLES

SECONDS = 35.0
KILL_AT_S = (10.0, 20.0)  # data time (s since the first scan) of each SIGKILL
FLUSH_S = 1.0  # [recorder] flush_s (the default)


def simulate(folder: Path, seconds: float) -> Path:
    return simulated_hall(folder, seconds, "once")


def log_lines(site_path: Path) -> dict[str, int]:
    site = load_site(site_path)
    return {s.id: sum(1 for line in s.path.open() if line.strip()) for s in site.sensors}


async def kill_recorder_twice(site, endpoint: str, proc: subprocess.Popen) -> dict:
    """Watch the statuses; SIGKILL the recorder at KILL_AT_S of data, then, once every sensor
    has published its whole log, SIGTERM the run. Returns what happened, with times."""
    os.environ["PEOPLEFLOW_BUS"] = endpoint
    sensors = [s.id for s in site.sensors]
    seen: dict = {"pids": [], "kills": [], "restarts": [], "scans": {}, "first_scan": None}
    try:
        async with Bus(site, "test-watch") as bus:
            sub = bus.subscribe(bus.keys.status("*"))
            async with asyncio.timeout(SECONDS + 120):
                async for _key, msg in sub.messages():
                    now = time.time()
                    name, counters = msg["service"], msg["counters"]
                    if name in sensors:
                        seen["scans"][name] = counters.get("scans", 0)
                        if seen["first_scan"] is None and counters.get("scans", 0) > 0:
                            seen["first_scan"] = now
                        if msg["state"] in ("draining", "done"):
                            seen.setdefault("ended", set()).add(name)
                    if name == "recorder" and msg["state"] == "running":
                        pid = counters.get("pid")
                        if pid and (not seen["pids"] or seen["pids"][-1] != pid):
                            seen["pids"].append(pid)
                            if seen["kills"]:
                                seen["restarts"].append(now - seen["kills"][-1])
                    n = len(seen["kills"])
                    if (n < len(KILL_AT_S) and seen["first_scan"] is not None and len(seen["pids"]) == n + 1
                            and now - seen["first_scan"] >= KILL_AT_S[n]):
                        os.kill(seen["pids"][-1], signal.SIGKILL)
                        seen["kills"].append(time.time())
                    if set(sensors) <= seen.get("ended", set()) and len(seen["pids"]) == len(KILL_AT_S) + 1:
                        if proc.poll() is None:
                            proc.send_signal(signal.SIGTERM)
                        return seen
                    if proc.poll() is not None:
                        return seen
    finally:
        del os.environ["PEOPLEFLOW_BUS"]
    return seen


def envelope(payload: bytes) -> tuple[int | None, int | None, int | None]:
    """(seq, stamp_ns, pid of a status message) of a recorded payload."""
    try:
        msg = messages.decode(payload, check=False)
    except messages.MessageError:
        return None, None, None
    if not isinstance(msg, dict):
        return None, None, None
    pid = msg.get("counters", {}).get("pid") if msg.get("kind") == "status" else None
    return msg.get("seq"), msg.get("stamp_ns"), pid


@pytest.mark.slow
def test_a_recorder_killed_twice_records_every_message_once(tmp_path):
    site_path = simulate(tmp_path / "sim", SECONDS)
    site = load_site(site_path)
    out = tmp_path / "out"
    seen, rc, err = run_live_driven(site_path, out, tmp_path / "run.stderr",
                                    lambda endpoint, proc: kill_recorder_twice(site, endpoint, proc), wait_s=90)
    print("\n".join(line for line in err.splitlines() if "recorder" in line))
    assert len(seen["kills"]) == 2 and len(seen["pids"]) == 3, f"the recorder was not killed and restarted twice: {seen}\n{err[-3000:]}"
    assert rc == 0, err[-3000:]
    assert "Traceback" not in err, err[-3000:]

    # --- the capture set: every message once ---
    damaged: list[str] = []
    by_topic: dict[str, list[bytes]] = {}
    for m in iter_raw(out, report=damaged.append):
        by_topic.setdefault(m.topic, []).append(m.data)
    doubled: dict[str, int] = {}
    for topic, payloads in by_topic.items():
        if topic.startswith("foxglove/") and not (topic.startswith("foxglove/scan/") or topic == "foxglove/people"):
            continue  # transforms are re-sent in each file on purpose (each file stands alone)
        counts = Counter(payloads)
        extra = sum(c - 1 for c in counts.values())
        # per (producer incarnation, seq): a status message names its process; nothing else
        # was restarted in this run, so elsewhere the topic's seqs alone must be unique
        keys = Counter()
        for p in payloads:
            seq, _stamp, pid = envelope(p)
            if seq is not None:
                keys[(pid, seq) if topic.split("/")[2:3] == ["status"] else seq] += 1
        if topic.split("/")[2:3] != ["flow"]:  # a flow message has no incarnation of its own to tell
            extra = max(extra, sum(c - 1 for c in keys.values()))
        if extra:
            doubled[topic] = extra
    scans_doubled = sum(n for t, n in doubled.items() if t.endswith("/scan") and t.startswith("pf/"))
    # --- what was lost: at most the flush interval plus each restart's time, per kill ---
    expected = log_lines(site_path)
    lost = {}
    for sensor, n in expected.items():
        seqs = {envelope(p)[0] for p in by_topic.get(f"pf/{site.name}/sensor/{sensor}/scan", [])}
        lost[sensor] = n - len(seqs & set(range(n)))
    # --- the CSVs: no row twice, and row for row what the capture's messages give ---
    csv_doubled = {}
    for name, *_ in TABLES.values():
        lines = (out / name).read_text().splitlines()[1:]
        csv_doubled[name] = sum(c - 1 for c in Counter(lines).values())
    from peopleflow.io.capture import read_capture

    want: dict[str, list[str]] = {name: [] for name, *_ in TABLES.values()}
    for _topic, msg, _log in read_capture(out, kinds=list(TABLES), report=None):
        name, _header, _mobile, rows = TABLES[msg["kind"]]
        want[name] += rows(msg, site.reference.mobile)
    print(f"kills={len(seen['kills'])} restarts_s={[round(r, 2) for r in seen['restarts']]} lost={lost} "
          f"doubled={doubled} scans_doubled={scans_doubled} csv_doubled={csv_doubled} damaged={len(damaged)}")
    assert not doubled, f"messages recorded twice: {doubled}"
    assert not any(csv_doubled.values()), f"CSV rows written twice: {csv_doubled}"
    for name, rows in want.items():
        assert (out / name).read_text().splitlines()[1:] == rows, f"{name} does not match the capture"
    for sensor, n in expected.items():
        rate = n / SECONDS
        # per kill: the flush interval (checked every 0.1 s) and the restart (kill -> new status;
        # the new recorder subscribed a little before), with half a second for the bus
        allowed = sum(FLUSH_S + 0.5 + r for r in seen["restarts"]) * rate + 5
        assert lost[sensor] <= allowed, f"{sensor}: {lost[sensor]} scans lost, more than {allowed:.0f}"
