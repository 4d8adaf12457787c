#!/usr/bin/env python3
"""Replay throughput: scans per second end to end, from log files through the bus into
the recorder (`peopleflow run --fast --record-only`), and peak memory of every process.

    .venv/bin/python tools/bench_replay.py [--minutes 10] [--sensors 2] [--full]

Writes synthetic SICK CSV logs (1081 beams, 25 Hz each) into a temporary folder, runs
the graph as real processes and prints scans/s and the peak RSS of the process tree.
`--full` runs the whole graph (fusion, tracking, events) instead of capture only.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from peopleflow.bus import free_loopback_endpoint


def write_logs(folder: Path, minutes: float, sensors: int, rate_hz: float = 25.0) -> tuple[Path, int]:
    rng = np.random.default_rng(0)
    n = int(minutes * 60 * rate_hz)
    base = rng.integers(2000, 20000, 1081)
    total = 0
    lines = [f'[site]\nname = "bench{os.getpid()}"\n']
    for s in range(sensors):
        path = folder / f"sick{s}.csv"
        t0 = 1_375_192_800_000 + s * 7
        with path.open("w") as f:
            for i in range(n):
                ranges = base + rng.integers(-20, 20, 1081)
                f.write(f"{t0 + int(i * 1000 / rate_hz)};" + ";".join(map(str, ranges)) + "\n")
        total += n
        pose = "pose = { x = 0.0, y = 0.0, yaw = 0.0 }\n" if s == 0 else f"pose = {{ x = {s}.0, y = 0.0, yaw = 0.0 }}\n"
        lines.append(f'[[sensor]]\nid = "sick{s}"\nmodel = "sick_lms1xx"\nsource = "file:{path.name}"\n{pose}')
    site = folder / "site.toml"
    site.write_text("\n".join(lines))
    return site, total


def tree_rss_kb(root_pid: int) -> int:
    """Sum of VmRSS of a process and all its descendants (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
        except (OSError, ValueError, IndexError):
            continue
    total, stack = 0, [root_pid]
    while stack:
        pid = stack.pop()
        stack.extend(children.get(pid, []))
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of log per sensor (default 10)")
    ap.add_argument("--sensors", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="whole graph instead of capture only")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        t = time.time()
        site, total = write_logs(folder, args.minutes, args.sensors)
        print(f"logs: {args.sensors} x {args.minutes:g} min of 1081-beam scans at 25 Hz = {total} scans "
              f"({time.time() - t:.1f} s to write)")
        env = dict(os.environ, PEOPLEFLOW_BUS=free_loopback_endpoint())
        argv = [sys.executable, "-m", "peopleflow.cli", "run", str(site), "--out", str(folder / "out"), "--fast"]
        if not args.full:
            argv.append("--record-only")
        t = time.time()
        proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        peak, samples = 0, []
        stop = threading.Event()

        def sample() -> None:
            nonlocal peak
            while not stop.is_set():
                rss = tree_rss_kb(proc.pid)
                peak = max(peak, rss)
                samples.append((time.time() - t, rss))
                time.sleep(0.5)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        _, err = proc.communicate()
        wall = time.time() - t
        stop.set()
        th.join()
        if proc.returncode != 0:
            print(err, file=sys.stderr)
            print(f"run failed with status {proc.returncode}")
            return 1
        size = sum(p.stat().st_size for p in (folder / "out").glob("*.mcap"))
        print(f"graph: {'full' if args.full else 'capture only (replayers -> bus -> recorder)'}")
        print(f"wall time: {wall:.1f} s including start-up and drain")
        print(f"throughput: {total / wall:,.0f} scans/s end to end ({total * 1081 * 4 / wall / 1e6:.1f} MB/s of ranges)")
        print(f"capture: {size / 1e6:.1f} MB")
        third = len(samples) // 3
        if third:
            early = max(r for _, r in samples[:third])
            late = max(r for _, r in samples[-third:])
            print(f"memory: peak {peak / 1024:.0f} MiB for the process tree; first third {early / 1024:.0f} MiB, "
                  f"last third {late / 1024:.0f} MiB")
        else:
            print(f"memory: peak {peak / 1024:.0f} MiB")
        print(err.strip().splitlines()[-1] if err.strip() else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
