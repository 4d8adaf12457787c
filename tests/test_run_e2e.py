"""`peopleflow run` end to end: real processes, the real bus, real MCAP files, simulated logs."""

from __future__ import annotations

import asyncio
import csv
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from busutil import PEOPLEFLOW, free_port, isolated_env
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario

TRACKS_HEADER = "t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state"
EVENTS_HEADER = "t_ms,track_id,event,x_m,y_m,angle_rad,portal"
DETECTIONS_HEADER = "t_ms,x_m,y_m,score"


def simulated_site(folder: Path, seconds: float, seed: int = 3) -> Path:
    return write_scenario(presets.get("hall"), seconds, folder, seed=seed, include_poses=True)


def log_lines(site_path: Path) -> dict[str, int]:
    site = load_site(site_path)
    return {s.id: sum(1 for line in s.path.open() if line.strip()) for s in site.sensors}


def scan_seqs(capture: Path) -> dict[str, list[int]]:
    """Per sensor, the seqs of the scan messages in the capture, in log order (read with mcap directly)."""
    out: dict[str, list[int]] = {}
    with capture.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.topic.endswith("/scan") and channel.message_encoding == "msgpack":
                msg = messages.decode(message.data)
                assert msg["sensor"] == channel.topic.split("/")[-2]
                out.setdefault(msg["sensor"], []).append(msg["seq"])
                assert schema is not None and schema.encoding == "jsonschema"
    return out


def header(path: Path) -> str:
    return path.read_text().splitlines()[0]


def run(site: Path, out: Path, *extra: str, timeout: float = 400) -> subprocess.CompletedProcess:
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    return subprocess.run([PEOPLEFLOW, "run", str(site), "--out", str(out), *extra], env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def ten_minutes(tmp_path_factory) -> Path:
    return simulated_site(tmp_path_factory.mktemp("sim10"), 600.0)


@pytest.mark.slow
def test_fast_replay_of_ten_minutes_arrives_complete(ten_minutes, tmp_path):
    out = tmp_path / "out"
    r = run(ten_minutes, out, "--fast")
    assert r.returncode == 0, r.stderr[-3000:]
    expected = log_lines(ten_minutes)
    got = scan_seqs(out / "capture.mcap")
    assert set(got) == set(expected)
    for sensor, n in expected.items():
        assert got[sensor] == list(range(n)), f"{sensor}: scans missing or out of order"
    assert header(out / "tracks.csv") == TRACKS_HEADER
    assert header(out / "events.csv") == EVENTS_HEADER
    assert header(out / "detections.csv") == DETECTIONS_HEADER
    rows = list(csv.DictReader((out / "tracks.csv").open()))
    assert rows, "a ten-minute hall has people in it"
    frames = {row["t_ms"] for row in rows}
    assert len(frames) <= expected["sick"], "at most one fused frame per reference scan"


def test_record_only_fast_replay(tmp_path):
    site = simulated_site(tmp_path / "sim", 20.0)
    out = tmp_path / "out"
    r = run(site, out, "--fast", "--record-only", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    expected = log_lines(site)
    got = scan_seqs(out / "capture.mcap")
    assert {k: len(v) for k, v in got.items()} == expected
    assert all(v == sorted(v) for v in got.values())


@pytest.mark.realtime
def test_a_crashed_service_is_restarted_and_sigterm_stops_cleanly(tmp_path):
    """Kill the tracking process by PID mid-run: the supervisor restarts it; SIGTERM then
    stops everything, the recorder last, leaving a complete, indexed capture."""
    site_path = simulated_site(tmp_path / "sim", 120.0)
    site = load_site(site_path)
    out = tmp_path / "out"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = isolated_env(endpoint)
    proc = subprocess.Popen([PEOPLEFLOW, "run", str(site_path), "--out", str(out)], env=env,
                            stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        pids = asyncio.run(_kill_tracking_and_watch(site, endpoint))
        assert len(pids) >= 2 and pids[0] != pids[-1], f"tracking was not restarted: pids seen {pids}"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "restarting" in err
    with (out / "capture.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0, "the capture is closed and indexed"


@pytest.mark.slow
def test_fast_run_finishes_when_a_stage_crashes(tmp_path):
    """--fast with a stage SIGKILLed mid-run: the restarted stage rejoins the flow control (its
    producers stop waiting for what it can no longer receive), the run ends by itself, and the
    capture still holds every scan."""
    site_path = simulated_site(tmp_path / "sim", 300.0)
    site = load_site(site_path)
    out = tmp_path / "out"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([PEOPLEFLOW, "run", str(site_path), "--out", str(out), "--fast"],
                            env=isolated_env(endpoint), stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        pids = asyncio.run(_kill_tracking_and_watch(site, endpoint, after_frames=1500))
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert len(pids) >= 2 and pids[0] != pids[-1], f"tracking was not restarted: pids seen {pids}"
    assert proc.returncode == 0, err[-3000:]
    assert "restarting" in err
    expected = log_lines(site_path)
    got = scan_seqs(out / "capture.mcap")
    for sensor, n in expected.items():
        assert got[sensor] == list(range(n)), f"{sensor}: scans missing or out of order"
    rows = list(csv.DictReader((out / "tracks.csv").open()))
    last_ms = max(float(r["t_ms"]) for r in rows)
    first_ms = min(float(r["t_ms"]) for r in rows)
    assert last_ms - first_ms > 200_000, "the restarted tracking went on to the end of the log"


async def _kill_tracking_and_watch(site, endpoint: str, after_frames: int = 0) -> list[int]:
    """SIGKILL the tracking process once it reports `after_frames` frames; the pids it ran as."""
    import os

    os.environ["PEOPLEFLOW_BUS"] = endpoint
    try:
        async with Bus(site, "test-watch") as bus:
            sub = bus.subscribe(bus.keys.status("tracking"))
            pids: list[int] = []
            deadline = time.time() + 90
            async with asyncio.timeout(100):
                async for _key, msg in sub.messages():
                    pid = msg["counters"].get("pid")
                    if msg["state"] != "running" or pid is None:
                        continue
                    if not pids and msg["counters"].get("frames", 0) < after_frames:
                        continue
                    if not pids or pids[-1] != pid:
                        pids.append(pid)
                        if len(pids) == 1:
                            os.kill(pid, signal.SIGKILL)
                    if len(pids) >= 2 or time.time() > deadline:
                        return pids
            return pids
    finally:
        del os.environ["PEOPLEFLOW_BUS"]


def test_a_capture_replays_into_the_graph_again(tmp_path):
    """Any capture can be re-processed: a site whose sources are `mcap:` replays the same scans."""
    site = simulated_site(tmp_path / "sim", 15.0)
    first = tmp_path / "first"
    assert run(site, first, "--fast", "--record-only", timeout=120).returncode == 0
    replay_site = tmp_path / "replay.toml"
    replay_site.write_text(
        '[site]\nname = "replayed"\n'
        + "".join(f'[[sensor]]\nid = "{s}"\nmodel = "laserscan"\nsource = "mcap:first/capture.mcap"\n'
                  for s in log_lines(site))
    )
    second = tmp_path / "second"
    r = run(replay_site, second, "--fast", "--record-only", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]

    def scans(capture: Path) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {}
        with capture.open("rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                if channel.topic.endswith("/scan") and channel.message_encoding == "msgpack":
                    msg = messages.decode(message.data)
                    out.setdefault(msg["sensor"], []).append((msg["stamp_ns"], msg["ranges"]))
        return out

    a, b = scans(first / "capture.mcap"), scans(second / "capture.mcap")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a), "stamps and ranges replay unchanged"
