#!/usr/bin/env python3
"""The whole pipeline: speed of `peopleflow run --fast` against real time, peak memory of
the process tree, and live latency from a scan's arrival to its tracks message.

    .venv/bin/python tools/bench_pipeline.py [--minutes 30] [--latency-seconds 60]

1. Simulates the hall (two sensors) for --minutes, calibrates it, and runs the whole
   graph with --fast: prints wall time, the factor over real time and peak RSS.
   Also the CPU seconds of the whole tree (the kernel's count) and of each service (its
   own count, in the run summary), per reference frame.
2. Runs the graph on a shorter simulation at recorded speed (as a live site would
   deliver scans) and, on the bus, times each reference scan's arrival against the
   arrival of the tracks message of its frame: prints p50 / p99 / max latency, for the
   steady state (after the first --startup-seconds of frames) and the start-up apart.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_replay import run_sampled
from peopleflow import messages
from peopleflow.bus import Bus, free_loopback_endpoint
from peopleflow.config import load_site
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario


def simulate(folder: Path, seconds: float, seed: int) -> Path:
    t = time.time()
    site = write_scenario(presets.get("hall"), seconds, folder, seed=seed, include_poses=True)
    print(f"simulated {seconds / 60:g} min of the hall in {time.time() - t:.0f} s")
    t = time.time()
    subprocess.run([sys.executable, "-m", "peopleflow.cli", "calibrate", str(site), "--out",
                    str(folder / "calibration.json")], check=True, capture_output=True)
    print(f"calibrated in {time.time() - t:.0f} s")
    return site


def fast_run(site: Path, out: Path, seconds: float) -> None:
    env = dict(os.environ, PEOPLEFLOW_BUS=free_loopback_endpoint())
    argv = [sys.executable, "-m", "peopleflow.cli", "run", str(site), "--out", str(out), "--fast"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    run = run_sampled(argv, env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc, err, wall, peak, per_process = run.proc, run.err, run.wall, run.peak_kb, run.per_process
    if proc.returncode != 0:
        print(err[-4000:], file=sys.stderr)
        raise SystemExit(f"run --fast failed with status {proc.returncode}")
    print(f"run --fast: {seconds / 60:g} min of two-sensor data in {wall:.1f} s = {seconds / wall:.1f}x real time "
          f"(start-up and drain included); peak RSS of the process tree {peak / 1024:.0f} MiB")
    print("peak RSS per process: " + ", ".join(f"{k} {v / 1024:.0f} MiB" for k, v in sorted(per_process.items())))
    # CPU: all of it from the kernel (the run and every process it waited for), each
    # service's own from the run summary (its last status), the rest is the supervisor's
    total = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    per_service = {m.group(1): float(m.group(2)) for m in re.finditer(r"^  (\S+) +\S.*?restarts=\d+ .*?cpu_s=([0-9.]+)", err, re.M)}
    per_service["run"] = max(0.0, total - sum(per_service.values()))
    frames = seconds * 25.0  # reference frames (the hall's SICK at 25 Hz)
    print(f"CPU: {total:.1f} s in all = {total / frames * 1e3:.2f} ms per reference frame; " + ", ".join(
        f"{k} {v:.1f} s ({v / frames * 1e3:.2f} ms/frame)" for k, v in sorted(per_service.items())))


async def measure_latency(site_path: Path, out: Path, endpoint: str) -> list[tuple[int, float]]:
    """(reference scan seq, latency ms) of every frame whose scan and tracks were both seen."""
    site = load_site(site_path)
    ref = site.reference.id
    arrivals: dict[int, int] = {}
    latencies: list[tuple[int, float]] = []
    env = dict(os.environ, PEOPLEFLOW_BUS=endpoint)
    os.environ["PEOPLEFLOW_BUS"] = endpoint
    proc = subprocess.Popen([sys.executable, "-m", "peopleflow.cli", "run", str(site_path), "--out", str(out)],
                            env=env, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        await asyncio.sleep(1.0)
        async with Bus(site, "bench-latency") as bus:
            scans = bus.subscribe(bus.keys.scan(ref))
            tracks = bus.subscribe(bus.keys.tracks)

            async def read_scans() -> None:
                async for _key, payload in scans:
                    arrivals[messages.decode(payload, check=False)["seq"]] = time.perf_counter_ns()

            async def read_tracks() -> None:
                async for _key, payload in tracks:
                    now = time.perf_counter_ns()
                    seq = messages.decode(payload, check=False).get("scan_seqs", {}).get(ref)
                    if seq in arrivals:
                        latencies.append((seq, (now - arrivals.pop(seq)) / 1e6))

            readers = [asyncio.ensure_future(read_scans()), asyncio.ensure_future(read_tracks())]
            while proc.poll() is None:
                await asyncio.sleep(0.2)
            for r in readers:
                r.cancel()
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait()
    return latencies


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes for the --fast run (default 30)")
    ap.add_argument("--latency-seconds", type=float, default=60.0, help="simulated seconds for the live latency run")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--startup-seconds", type=float, default=3.0,
                    help="frames of the first seconds of the live run are start-up, reported apart")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.minutes > 0:
            site = simulate(folder / "fast", args.minutes * 60, args.seed)
            fast_run(site, folder / "fast-out", args.minutes * 60)
        if args.latency_seconds > 0:
            site = simulate(folder / "live", args.latency_seconds, args.seed)
            lat = asyncio.run(measure_latency(site, folder / "live-out", free_loopback_endpoint()))
            if not lat:
                print("latency: no frames measured")
                return 1
            seqs = np.array([s for s, _ in lat])
            a = np.array([v for _, v in lat])
            first = seqs.min()
            start = seqs < first + args.startup_seconds * 25.0  # the SICK reference at 25 Hz

            def line(what: str, v: np.ndarray) -> None:
                if v.size:
                    print(f"live latency, {what}, reference scan arrival -> its tracks message, {v.size} frames: "
                          f"p50 {np.percentile(v, 50):.1f} ms, p99 {np.percentile(v, 99):.1f} ms, max {v.max():.1f} ms")

            line(f"steady state (after the first {args.startup_seconds:g} s)", a[~start])
            line(f"start-up (first {args.startup_seconds:g} s)", a[start])
            line("all frames", a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
