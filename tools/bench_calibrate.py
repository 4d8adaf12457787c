"""Benchmark: calibration wall time for minutes of two-sensor simulated data (target < 60 s
for 5 minutes), with the errors against the simulator's truth.

    .venv/bin/python tools/bench_calibrate.py [--minutes 5] [--preset hall] [--seed 0] [--files]

The simulation is not timed. With --files the logs are written (SICK CSV + Hokuyo text)
and `peopleflow calibrate` is timed end to end (reading the logs included).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from peopleflow.algorithms import icp
from peopleflow.calibration import CalibrationParams, SensorRecording, calibrate
from peopleflow.sim import presets, simulate, write_simulation


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--preset", default="hall")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--files", action="store_true", help="time `peopleflow calibrate` on written logs")
    args = ap.parse_args()
    t0 = time.perf_counter()
    res = simulate(presets.get(args.preset), args.minutes * 60.0, seed=args.seed)
    sim_s = time.perf_counter() - t0
    counts = {k: len(v) for k, v in res.scans.items()}
    print(f"simulated {args.preset}, {args.minutes:g} min, seed {args.seed}: {counts} scans in {sim_s:.1f} s (not timed)")
    truth = {s.id: s for s in res.sensors}
    if args.files:
        from peopleflow import cli

        with tempfile.TemporaryDirectory() as tmp:
            site = write_simulation(res, Path(tmp) / "site")
            out = Path(tmp) / "cal.json"
            t0 = time.perf_counter()
            rc = cli.main(["calibrate", str(site), "--out", str(out)])
            wall = time.perf_counter() - t0
            if rc != 0:
                return rc
            doc = json.loads(out.read_text())
    else:
        recs = [SensorRecording.from_scans(s.id, res.scans[s.id]) for s in res.sensors]
        t0 = time.perf_counter()
        doc = calibrate(recs, CalibrationParams(seed=args.seed)).to_json()
        wall = time.perf_counter() - t0
    for sid, f in doc["sensors"].items():
        if sid == doc["reference"]:
            continue
        t = truth[sid]
        dpos, dyaw = icp.pose_distance((f["x"], f["y"], f["yaw"]), (t.x, t.y, t.yaw))
        print(f"{sid}: position error {dpos * 100:.2f} cm, yaw error {math.degrees(dyaw):.3f} deg, "
              f"time offset error {abs(f['time_offset_ms'] - t.time_offset_ms):.2f} ms")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"calibration wall time: {wall:.1f} s for {args.minutes:g} min of two-sensor data "
          f"(target < 60 s; load average {load:.1f} on {os.cpu_count()} CPUs)")
    return 0 if wall < 60.0 else 1


if __name__ == "__main__":
    sys.exit(main())
