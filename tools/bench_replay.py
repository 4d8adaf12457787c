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
from dataclasses import dataclass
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


def tree_pids(root_pid: int) -> list[int]:
    """A process and all its descendants, from the kernel's children lists (Linux /proc):
    a handful of reads, not a walk over every process of the machine, so the sampler
    takes next to nothing from the run it measures."""
    out, stack = [], [root_pid]
    while stack:
        pid = stack.pop()
        out.append(pid)
        try:
            tasks = list(Path(f"/proc/{pid}/task").iterdir())
        except OSError:
            continue
        for task in tasks:
            try:
                stack.extend(int(c) for c in (task / "children").read_text().split())
            except (OSError, ValueError):
                continue
    return out


def tree_rss_kb(root_pid: int, per_process: dict[str, int] | None = None) -> int:
    """Sum of VmRSS of a process and all its descendants; per_process keeps each one's peak."""
    total = 0
    for pid in tree_pids(root_pid):
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    kb = int(line.split()[1])
                    total += kb
                    if per_process is not None:
                        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                        name = argv[argv.index(b"service") + 1].decode() if b"service" in argv else "run"
                        per_process[name] = max(per_process.get(name, 0), kb)
        except (OSError, ValueError):
            pass
    return total


@dataclass
class SampledRun:
    proc: subprocess.Popen
    err: str
    wall: float
    peak_kb: int
    samples: list[tuple[float, int]]  # (seconds since start, RSS of the tree in kB)
    per_process: dict[str, int]  # service name -> its peak RSS in kB


def run_sampled(argv: list[str], env: dict[str, str], period_s: float = 0.5) -> SampledRun:
    """Run a command to its end, sampling the RSS of its process tree."""
    t = time.time()
    proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    run = SampledRun(proc, "", 0.0, 0, [], {})
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            rss = tree_rss_kb(proc.pid, run.per_process)
            run.peak_kb = max(run.peak_kb, rss)
            run.samples.append((time.time() - t, rss))
            time.sleep(period_s)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    _, run.err = proc.communicate()
    run.wall = time.time() - t
    stop.set()
    th.join()
    return run


def steady_rate(out: Path) -> tuple[int, float]:
    """Scans in the capture and the rate between the first and the last one recorded (start-up excluded)."""
    from mcap.reader import make_reader

    n, first, last = 0, None, None
    for path in sorted(out.glob("capture*.mcap")):
        with path.open("rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                if channel.topic.endswith("/scan") and channel.message_encoding == "msgpack":
                    n += 1
                    first = message.log_time if first is None else min(first, message.log_time)
                    last = message.log_time if last is None else max(last, message.log_time)
    span = (last - first) / 1e9 if n > 1 else float("nan")
    return n, n / span if span else float("nan")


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
        run = run_sampled(argv, env)
        proc, err, wall, peak, samples, per_process = run.proc, run.err, run.wall, run.peak_kb, run.samples, run.per_process
        if proc.returncode != 0:
            print(err, file=sys.stderr)
            print(f"run failed with status {proc.returncode}")
            return 1
        size = sum(p.stat().st_size for p in (folder / "out").glob("*.mcap"))
        print(f"graph: {'full' if args.full else 'capture only (replayers -> bus -> recorder)'}")
        print(f"wall time: {wall:.1f} s including start-up and drain")
        recorded, rate = steady_rate(folder / "out")
        print(f"recorded: {recorded} of {total} scans")
        print(f"throughput: {rate:,.0f} scans/s end to end into the recorder, first to last scan "
              f"({total / wall:,.0f} scans/s over the whole command)")
        print(f"capture: {size / 1e6:.1f} MB")
        third = len(samples) // 3
        if third:
            early = max(r for _, r in samples[:third])
            late = max(r for _, r in samples[-third:])
            print(f"memory: peak {peak / 1024:.0f} MiB for the process tree; first third {early / 1024:.0f} MiB, "
                  f"last third {late / 1024:.0f} MiB")
        else:
            print(f"memory: peak {peak / 1024:.0f} MiB")
        print("peak RSS per process: " + ", ".join(f"{k} {v / 1024:.0f} MiB" for k, v in sorted(per_process.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
