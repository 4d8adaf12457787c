"""`peopleflow events --site SITE`: print a site's events live as they happen.

A table like the crossroads paper's Table II: frame, person, event, heading in
multiples of pi, plus the time (reference clock), the position and the portal.
Runs until Ctrl-C, or `--duration` seconds, or `--count` events.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from datetime import UTC, datetime

from ..bus import Bus
from ..config import load_site

HEADER = f"{'frame':>7}  {'person':>6}  {'event':<5}  {'heading':>8}  {'time (UTC)':<23}  {'x':>7} {'y':>7}  portal"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", required=True, help="site file (TOML)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--count", type=int, help="stop after this many events")


def format_event(msg: dict) -> str:
    t = datetime.fromtimestamp(int(msg["stamp_ns"]) / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
    heading = f"{float(msg['angle']) / math.pi:+.2f}pi"
    return (f"{int(msg.get('frame', -1)):>7}  {int(msg['track_id']):>6}  {msg['event']:<5}  {heading:>8}  {t:<23}  "
            f"{float(msg['x']):7.2f} {float(msg['y']):7.2f}  {msg.get('portal', '')}")


async def _run(args: argparse.Namespace) -> int:
    site = load_site(args.site, check_files=False)
    async with Bus(site, f"events-cli-{int(time.time() * 1000) % 100000}") as bus:
        sub = bus.subscribe(bus.keys.events("*"))
        print(HEADER, flush=True)
        n = 0
        deadline = None if args.duration is None else time.monotonic() + args.duration

        async def consume() -> None:
            nonlocal n
            async for _key, msg in sub.messages(on_bad=lambda k, e: print(f"bad event on {k}: {e}", file=sys.stderr)):
                if msg.get("kind") != "event":
                    continue
                print(format_event(msg), flush=True)
                n += 1
                if args.count is not None and n >= args.count:
                    return

        task = asyncio.ensure_future(consume())
        try:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            await asyncio.wait([task], timeout=timeout)
        finally:
            task.cancel()
    return 0


def main(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_run(args))
    except KeyboardInterrupt:
        return 130
