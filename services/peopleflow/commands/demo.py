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
import os
import time
from pathlib import Path
from typing import Any

from .. import graph
from ..bus import ENV_ENDPOINT, free_loopback_endpoint
from ..config import load_site
from ..supervisor import RunOptions, Supervisor


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("peopleflow-demo"), help="output folder (default ./peopleflow-demo)")
    p.add_argument("--duration", type=float, default=180.0, help="simulated seconds (default 180)")
    p.add_argument("--speed", type=float, default=6.0, help="replay speed factor; 0 = as fast as possible (default 6)")
    p.add_argument("--seed", type=int, default=1)


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


class Console:
    """The live view: services coming up, progress, and each event as it happens."""

    def __init__(self, site_services: list[str], sim_duration: float):
        self.expected = site_services
        self.up: set[str] = set()
        self.sim_duration = sim_duration
        self.t0_ns: int | None = None
        self.last_progress = 0.0
        self.tracks = 0
        self.events = 0
        self.frames = 0

    def __call__(self, key: str, msg: dict[str, Any]) -> None:
        kind = msg["kind"]
        if kind == "status":
            name = msg["service"]
            if name not in self.up and msg["state"] in ("running", "draining", "done"):
                self.up.add(name)
                print(f"  service up: {name:<10} ({len(self.up)}/{len(self.expected)})", flush=True)
            if name == "tracking":
                self.frames = int(msg.get("counters", {}).get("frames", self.frames))
                self.tracks = int(msg.get("counters", {}).get("tracks_confirmed", self.tracks))
            now = time.time()
            if now - self.last_progress >= 2.0 and name == "fusion":
                self.last_progress = now
                sim_s = msg.get("counters", {}).get("frame_time_s")
                shown = f"{float(sim_s):6.1f} / {self.sim_duration:.0f} s simulated" if sim_s is not None else ""
                print(f"  progress: {shown}  frames={self.frames} tracks={self.tracks} events={self.events}", flush=True)
        elif kind == "event":
            self.events += 1
            if self.t0_ns is None:
                self.t0_ns = msg["stamp_ns"]
            t = (msg["stamp_ns"] - self.t0_ns) / 1e9
            portal = f" via {msg['portal']}" if msg.get("portal") else ""
            print(f"  event  t={t:7.2f}s  person {msg['track_id']:>4}  {msg['event']:<5} "
                  f"heading {msg['angle'] / 3.141592653589793:+.2f} pi{portal}", flush=True)


def main(args: argparse.Namespace) -> int:
    from ..sim import presets
    from ..sim.writer import write_scenario

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault(ENV_ENDPOINT, free_loopback_endpoint())

    print(f"peopleflow demo: simulating {args.duration:.0f} s of the crossroads hall (seed {args.seed}) ...", flush=True)
    t = time.time()
    site_path = write_scenario(presets.get("hall"), args.duration, out / "sim", seed=args.seed)
    print(f"  wrote logs, site file and ground truth to {out / 'sim'} in {time.time() - t:.1f} s", flush=True)
    site = load_site(site_path)

    ran = ["simulate"]
    if have("peopleflow.commands.calibrate"):
        from .calibrate import calibrate_site

        print("peopleflow demo: calibrating (background models, ICP, temporal alignment) ...", flush=True)
        t = time.time()
        report = calibrate_site(site, site.calibration_file)
        for line in report:
            print(f"  {line}", flush=True)
        print(f"  calibration written to {site.calibration_file} in {time.time() - t:.1f} s", flush=True)
        ran.append("calibrate")
    else:
        print("peopleflow demo: calibration is not part of this build; running with the site file's poses", flush=True)

    missing = [s for s in graph.STAGES + (graph.RECORDER,) if not have(f"peopleflow.services.{s}")]
    if missing:
        print(f"peopleflow demo: stages not in this build yet: {', '.join(missing)}; running what exists", flush=True)
    speed = args.speed
    print(f"peopleflow demo: running the service graph ({'as fast as possible' if speed <= 0 else f'{speed:g}x real time'}) ...", flush=True)
    console = Console([s.name for s in graph.services(site)], args.duration)
    sup = Supervisor(site, RunOptions(out_dir=out, fast=speed <= 0, speed=max(speed, 1.0)), on_event=console)
    t = time.time()
    rc = asyncio.run(sup.run())
    print(f"peopleflow demo: graph finished in {time.time() - t:.1f} s (exit {rc})", flush=True)
    for line in sup.summary():
        print(line, flush=True)
    ran.append("run")

    if have("peopleflow.evaluation") and (out / "tracks.csv").exists():
        from ..evaluation import evaluate_files

        print("peopleflow demo: scoring against the simulator's ground truth ...", flush=True)
        for line in evaluate_files(out, out / "sim" / "truth"):
            print(f"  {line}", flush=True)
        ran.append("eval")
    outputs = [p.name for p in sorted(out.iterdir()) if p.is_file()]
    print(f"peopleflow demo: ran {', '.join(ran)}; outputs in {out}: {', '.join(outputs)}", flush=True)
    return rc if rc else (0 if (out / "capture.mcap").exists() else 1)

