"""Recorder-alone throughput: synthetic 1081-beam scans over the real bus into a recorder process.

    .venv/bin/python tools/bench_recorder.py [--scans 50000] [--sensors 2] [--window 256] [--live]

This process hosts the bus endpoint and publishes pre-encoded scan messages
(several sensors, 50 Hz stamps) under the same flow control as a --fast
replay: at most `--window` scans ahead of what the recorder has acknowledged.
It prints scans/s end to end (first publish -> last ack), the recorder's own
CPU time per scan (robust against other load on the machine), its peak RSS
(VmHWM) and RSS at the middle and the end of the run (flat memory), and the
capture size. `--live` runs the recorder without --fast (zstd level 3).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import numpy as np  # noqa: E402

from peopleflow import graph, messages  # noqa: E402
from peopleflow.bus import Bus, free_loopback_endpoint  # noqa: E402
from peopleflow.config import load_site  # noqa: E402
from recorder_util import start_recorder, write_site  # noqa: E402


def proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_mem_kb(pid: int) -> tuple[int, int]:
    rss = hwm = 0
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
            elif line.startswith("VmHWM:"):
                hwm = int(line.split()[1])
    return rss, hwm


async def bench(args: argparse.Namespace) -> int:
    endpoint = free_loopback_endpoint()
    os.environ["PEOPLEFLOW_BUS"] = endpoint
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sensors = tuple(f"s{i}" for i in range(args.sensors))
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        folder = Path(tmp)
        name = f"bench{os.getpid()}"
        site_path = write_site(folder, name, sensors, recorder=args.recorder_toml)
        site = load_site(site_path)
        per_sensor = args.scans // len(sensors)
        # Distinct ranges for every scan of a chunk (a repeated profile would compress away).
        rng = np.random.default_rng(3)
        profiles = []
        for _ in range(args.variants):
            r = rng.uniform(0.5, 20.0, 1081).astype(np.float32)
            r[rng.random(1081) < 0.05] = np.nan
            profiles.append(messages.f32_bytes(r))
        templates = {s: messages.make("scan", s, 0, 0, sensor=s, angle_min=-2.356194490192345,
                                      angle_increment=0.004363323129985824, range_min=0.05, range_max=20.0,
                                      ranges=b"") for s in sensors}
        t_first = 1_375_192_800_000_000_000

        def payload(s: str, i: int) -> bytes:
            m = templates[s]
            m["seq"], m["stamp_ns"], m["ranges"] = i, t_first + i * 20_000_000, profiles[i % len(profiles)]
            return messages.encode(m, check=False)
        async with Bus(site, "bench", listen=True) as bus:
            flows = bus.subscribe(bus.keys.flow("recorder"))
            proc = start_recorder(site_path, folder / "out", env, fast=not args.live)
            try:
                missing = await bus.wait_for_services(["recorder"], timeout=30)
                if missing:
                    print("recorder did not come up", file=sys.stderr)
                    return 1
                pubs = {s: bus.publisher(bus.keys.scan(s)) for s in sensors}
                acked = {graph.scan_stream(s): -1 for s in sensors}

                def read_acks() -> None:
                    for _k, payload in flows.drain_nowait():
                        for stream, seq in messages.decode(payload, check=False)["acked"].items():
                            if stream in acked and seq > acked[stream]:
                                acked[stream] = seq

                cpu0 = proc_cpu_s(proc.pid)
                mid_rss = 0
                t0 = time.perf_counter()
                for i in range(per_sensor):
                    for s in sensors:
                        stream = graph.scan_stream(s)
                        while i - acked[stream] > args.window:
                            read_acks()
                            if i - acked[stream] > args.window:
                                await asyncio.sleep(0.0005)
                        pubs[s].put_bytes(payload(s, i))
                    if i % 32 == 0:
                        read_acks()
                        await asyncio.sleep(0)
                    if i == per_sensor // 2:
                        mid_rss = proc_mem_kb(proc.pid)[0]
                while min(acked.values()) < per_sensor - 1:
                    read_acks()
                    await asyncio.sleep(0.0005)
                dt = time.perf_counter() - t0
                cpu = proc_cpu_s(proc.pid) - cpu0
                rss, hwm = proc_mem_kb(proc.pid)
                for s in sensors:
                    bus.publisher(bus.keys.end(s)).put(messages.make("end", s, 0, time.time_ns(), stream=graph.scan_stream(s), last_seq=per_sensor - 1))
                for stage in ("fusion", "tracking", "events"):
                    bus.publisher(bus.keys.end(stage)).put(messages.make("end", stage, 0, time.time_ns(), stream="x", last_seq=-1))
                out, err = await asyncio.to_thread(proc.communicate, timeout=60)
            finally:
                if proc.poll() is None:
                    proc.kill()
        n = per_sensor * len(sensors)
        size = sum(p.stat().st_size for p in (folder / "out").glob("*.mcap"))
        print(f"recorder bench: {n} scans of 1081 beams, {len(sensors)} sensors, window {args.window}, "
              f"{'live (zstd 3)' if args.live else '--fast (zstd 1)'}")
        print(f"  throughput : {n / dt:,.0f} scans/s end to end (publish -> recorder ack), {dt:.2f} s")
        print(f"  recorder   : {cpu:.2f} CPU s = {cpu / n * 1e6:.1f} us/scan -> {n / cpu:,.0f} scans per CPU-second")
        print(f"  memory     : peak RSS {hwm / 1024:.0f} MiB; RSS mid-run {mid_rss / 1024:.0f} MiB, end {rss / 1024:.0f} MiB")
        print(f"  capture    : {size / 1e6:.1f} MB ({size / n:.0f} B/scan; a Foxglove scan mirror only with --recorder-toml 'foxglove_scan_hz = 5')")
        print(f"  exit       : {proc.returncode}; {err.strip().splitlines()[-1] if err.strip() else ''}")
        return 0 if proc.returncode == 0 else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=50000)
    ap.add_argument("--sensors", type=int, default=2)
    ap.add_argument("--window", type=int, default=256)
    ap.add_argument("--variants", type=int, default=600, help="distinct range profiles (realistic compression)")
    ap.add_argument("--live", action="store_true", help="recorder without --fast")
    ap.add_argument("--recorder-toml", default="", help="extra [recorder] lines, e.g. 'foxglove = false'")
    return asyncio.run(bench(ap.parse_args()))


if __name__ == "__main__":
    sys.exit(main())
