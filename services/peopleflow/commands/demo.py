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
import time
from pathlib import Path
from typing import Any

from .. import cli, graph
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

    def __init__(self, site_services: list[str], sim_duration: float, reference: str, reference_rate_hz: float):
        self.expected = site_services
        self.reference = reference
        self.reference_scans = int(sim_duration * reference_rate_hz)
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
            counters = msg.get("counters", {})
            if name == "tracking":
                self.frames = int(counters.get("frames", self.frames))
                self.tracks = int(counters.get("tracks", self.tracks))
            now = time.time()
            if name == self.reference and now - self.last_progress >= 2.0:
                self.last_progress = now
                scans = int(counters.get("scans", 0))
                shown = min(1.0, scans / max(self.reference_scans, 1)) * self.sim_duration
                print(f"  progress: {shown:5.0f} / {self.sim_duration:.0f} s simulated  frames={self.frames} "
                      f"tracks now={self.tracks} events={self.events}", flush=True)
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
    speed = args.speed
    print(f"peopleflow demo: running the service graph ({'as fast as possible' if speed <= 0 else f'{speed:g}x real time'}) ...", flush=True)
    truth_cal = json.loads((out / "sim" / "truth" / "calibration.json").read_text())
    ref_rate = float(truth_cal["sensors"][site.reference.id].get("rate_hz", 25.0))
    console = Console([s.name for s in graph.services(site)], args.duration, site.reference.id, ref_rate)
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

