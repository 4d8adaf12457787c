"""A replayer process under --fast flow control: never more than the window ahead of its
slowest consumer, every scan delivered once and in order, an end marker, then it exits."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np

from busutil import free_port, isolated_env, unique_site_name
from peopleflow import graph, messages
from peopleflow.bus import Bus
from peopleflow.config import load_site
from peopleflow.services.base import FLOW_WINDOW


def write_sick_site(tmp_path, scans: int, name: str):
    rng = np.random.default_rng(0)
    lines = []
    for i in range(scans):
        ranges = rng.integers(500, 20000, 1081)
        lines.append(";".join([str(1_375_192_800_000 + 40 * i), *map(str, ranges)]))
    (tmp_path / "SICK.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "site.toml").write_text(
        f'[site]\nname = "{name}"\n[[sensor]]\nid = "sick"\nmodel = "sick_lms1xx"\nsource = "file:SICK.csv"\n'
    )
    return tmp_path / "site.toml"


async def consumer(site, name: str, n: int, delay_every: int, seen: list, acked: dict):
    """Pretends to be one consumer of the scan stream: acks slowly, records what it saw.
    acked[name] is its latest ack, set before the ack is sent: the replayer never knows a
    later one than that."""
    stream = graph.scan_stream("sick")
    async with Bus(site, name, listen=(name == "fusion")) as bus:
        sub = bus.subscribe(bus.keys.scan("sick"))
        ends = bus.subscribe(bus.keys.end("sick"))
        flow = bus.publisher(bus.keys.flow(name))
        bus.announce()
        async for _key, msg in sub.messages():
            seen.append(msg["seq"])
            if msg["seq"] % delay_every == 0:
                await asyncio.sleep(0.05)  # a slow stage
            acked[name] = msg["seq"]
            flow.put(messages.make("flow", name, len(seen), 0, service=name, acked={stream: acked[name]}))
            if msg["seq"] == n - 1:
                break
        async with asyncio.timeout(10):
            async for _key, end in ends.messages():
                return end


async def observer(site, n: int, acked: dict, ahead: list):
    """Not a consumer of the graph (the replayer does not wait for it, and it never falls
    behind): how far each scan, as it arrives, is ahead of the slowest consumer's ack.

    A lower bound of how far the replayer ran ahead when it sent the scan (the acks can only
    have moved on since), so it is at most the window; and with a slow consumer the replayer
    fills the window, so it comes close to it."""
    async with Bus(site, "observer") as bus:
        sub = bus.subscribe(bus.keys.scan("sick"))
        async for _key, msg in sub.messages():
            ahead.append(msg["seq"] - min(acked.values()))
            if msg["seq"] == n - 1:
                return


async def test_fast_replay_is_complete_ordered_and_bounded(tmp_path, monkeypatch):
    n = 1200
    name = unique_site_name("flow")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site_path = write_sick_site(tmp_path, n, name)
    env = isolated_env(endpoint)
    monkeypatch.setenv("PEOPLEFLOW_BUS", endpoint)
    site = load_site(site_path)
    seen_f, seen_r, ahead = [], [], []
    acked = {"fusion": -1, "recorder": -1}
    fusion = asyncio.ensure_future(consumer(site, "fusion", n, 100, seen_f, acked))
    watch = asyncio.ensure_future(observer(site, n, acked, ahead))
    await asyncio.sleep(0.3)
    # the slowest: 50 ms every 12 scans, at most 240 scans/s where the replayer reads thousands
    recorder = asyncio.ensure_future(consumer(site, "recorder", n, 12, seen_r, acked))
    proc = subprocess.Popen(
        [sys.executable, "-m", "peopleflow.cli", "service", "sick", "--site", str(site_path), "--fast"],
        env=env, stdin=subprocess.DEVNULL,
    )
    try:
        async with asyncio.timeout(120):
            end_f, end_r, _ = await asyncio.gather(fusion, recorder, watch)
            code = await asyncio.to_thread(proc.wait)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, "the replayer exits by itself once everything is acknowledged"
    assert seen_f == list(range(n)) and seen_r == list(range(n))
    assert end_f["stream"] == "sensor/sick/scan" and end_f["last_seq"] == n - 1
    assert len(ahead) > n // 2, "the observer saw the stream"
    print(f"the replayer ran up to {max(ahead)} scans ahead of the slowest ack (window {FLOW_WINDOW})")
    # never more than the window ahead of the slowest ack ...
    assert max(ahead) <= FLOW_WINDOW, max(ahead)
    # ... and the window is used: the replayer does not wait for each ack in turn
    assert max(ahead) > FLOW_WINDOW // 2, max(ahead)
