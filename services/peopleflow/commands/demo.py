"""`peopleflow demo [--out DIR] [--duration S]`: the embedded default.

Simulates the crossroads hall (a SICK and a Hokuyo with an unknown clock offset and
pose), calibrates it, runs the whole service graph on the simulated logs with a
live console (progress, services up, each event as it happens), and scores the
result against the simulator's ground truth. Needs no file of the user's.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

from .. import cli, graph, preflight
from ..bus import ENV_ENDPOINT, free_loopback_endpoint
from ..config import load_site
from ..console import Console
from ..errors import UserError, check_writable_dir
from ..supervisor import RunOptions, Supervisor


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("peopleflow-demo"), help="output folder (default ./peopleflow-demo)")
    p.add_argument("--duration", type=float, default=180.0, help="simulated seconds (default 180)")
    p.add_argument("--speed", type=float, default=6.0, help="replay speed factor; 0 = as fast as possible (default 6)")
    p.add_argument("--seed", type=int, default=1)


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def main(args: argparse.Namespace) -> int:
    from ..sim import presets
    from ..sim.writer import write_scenario

    out: Path = check_writable_dir(args.out)
    if args.duration <= 0:
        raise UserError(f"--duration {args.duration:g}: expected a positive number of simulated seconds")
    os.environ.setdefault(ENV_ENDPOINT, free_loopback_endpoint())

    print(f"peopleflow demo: simulating {args.duration:.0f} s of the crossroads hall (seed {args.seed}) ...", flush=True)
    t = time.time()
    site_path = write_scenario(presets.get("hall"), args.duration, out / "sim", seed=args.seed)
    print(f"  wrote logs, site file and ground truth to {out / 'sim'} in {time.time() - t:.1f} s", flush=True)
    site = load_site(site_path)

    ran = ["simulate"]
    if have("peopleflow.commands.calibrate"):
        print("peopleflow demo: calibrating (background models, ICP, temporal alignment) ...", flush=True)
        t = time.time()
        if cli.main(["calibrate", str(site_path), "--out", str(site.calibration_file),
                     "--plot", str(out / "calibration.png")]) != 0:
            print("peopleflow demo: calibration failed; running with the site file's poses", flush=True)
        else:
            ran.append("calibrate")
        print(f"  ({time.time() - t:.1f} s)", flush=True)
    else:
        print("peopleflow demo: calibration is not part of this build; running with the site file's poses", flush=True)

    missing = [s for s in graph.STAGES + (graph.RECORDER,) if not have(f"peopleflow.services.{s}")]
    if missing:
        print(f"peopleflow demo: stages not in this build yet: {', '.join(missing)}; running what exists", flush=True)
    preflight.check_run(site, out)
    speed = args.speed
    print(f"peopleflow demo: running the service graph ({'as fast as possible' if speed <= 0 else f'{speed:g}x real time'}) ...", flush=True)
    truth_cal = json.loads((out / "sim" / "truth" / "calibration.json").read_text())
    ref_rate = float(truth_cal["sensors"][site.reference.id].get("rate_hz", 25.0))
    console = Console([s.name for s in graph.services(site)], site.reference.id, sys.stdout,
                      sim_duration=args.duration, reference_scans=int(args.duration * ref_rate))
    sup = Supervisor(site, RunOptions(out_dir=out, fast=speed <= 0, speed=max(speed, 1.0)), on_event=console)
    t = time.time()
    rc = asyncio.run(sup.run())
    print(f"peopleflow demo: graph finished in {time.time() - t:.1f} s (exit {rc})", flush=True)
    for line in sup.summary():
        print(line, flush=True)
    ran.append("run")

    truth = out / "sim" / "truth"
    if have("peopleflow.commands.evaluate") and (out / "tracks.csv").exists():
        print("peopleflow demo: scoring against the simulator's ground truth ...", flush=True)
        cli.main(["eval", "--tracks", str(out / "tracks.csv"), "--truth", str(truth / "tracks.csv"),
                  "--events", str(out / "events.csv"), "--truth-events", str(truth / "events.csv"),
                  "--detections", str(out / "detections.csv")])
        ran.append("eval")
    outputs = [p.name for p in sorted(out.iterdir()) if p.is_file()]
    print(f"peopleflow demo: ran {', '.join(ran)}; outputs in {out}: {', '.join(outputs)}", flush=True)
    return rc if rc else (0 if (out / "capture.mcap").exists() else 1)

