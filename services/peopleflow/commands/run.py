"""`peopleflow run SITE --out DIR [--fast] [--duration S] [--speed X]`: the whole service graph."""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

from ..config import load_site
from ..supervisor import RunOptions, Supervisor


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("site", help="site file (TOML)")
    p.add_argument("--out", type=Path, required=True, help="output folder: tracks.csv, events.csv, detections.csv, capture.mcap")
    p.add_argument("--fast", action="store_true", help="replay recorded sources as fast as the pipeline allows, without dropping a scan")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor for recorded sources without --fast")
    p.add_argument("--record-only", action="store_true", help="capture only: drivers or replayers and the recorder, no processing")
    p.add_argument("--duration", type=float, help="stop this many seconds after the start (live sources; also caps a replay)")


def main(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    sup = Supervisor(site, RunOptions(out_dir=args.out, fast=args.fast, speed=args.speed, duration=args.duration,
                                         graph="record" if args.record_only else "full"))
    t0 = time.time()
    rc = asyncio.run(sup.run())
    print(f"peopleflow run: {site.name}: {time.time() - t0:.1f} s, outputs in {args.out}", file=sys.stderr)
    for line in sup.summary():
        print(line, file=sys.stderr)
    return rc
