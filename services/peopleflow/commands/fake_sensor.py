"""`peopleflow fake-sensor sick|hokuyo --port P ...`: serve a fake sensor on TCP, with fault injection.

Examples:
    peopleflow fake-sensor sick --port 2111 --protocol cola-b --rate 50 --beams 541
    peopleflow fake-sensor sick --port 2111 --replay ../shared/data/sick/20210302_lms111.pcapng.json
    peopleflow fake-sensor hokuyo --port 10940 --fault garbage@5 --fault disconnect@10
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

from ..fake_sensors.common import FAULTS, parse_fault
from ..signals import stop_signals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sensor", choices=("sick", "hokuyo"), help="which device to imitate")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 2111 for sick, 10940 for hokuyo; 0 = any free)")
    p.add_argument("--protocol", choices=("cola-a", "cola-b"), default="cola-a", help="SICK framing (default cola-a)")
    p.add_argument("--rate", type=float, default=None, help="scans per second (default 50 sick, 40 hokuyo)")
    p.add_argument("--beams", type=int, default=None, help="beams per scan (default 541 sick, 1081 hokuyo)")
    p.add_argument("--replay", type=Path, help="SICK: serve the scan telegrams of a Wireshark JSON export")
    p.add_argument("--once", action="store_true", help="with --replay: serve the capture once, then stay silent")
    p.add_argument("--intensities", action="store_true", help="SICK: send RSSI1 without being asked")
    p.add_argument("--start-stamp", type=int, default=0,
                   help="initial device clock (SICK: microseconds, Hokuyo: milliseconds; e.g. 16767216 = 10 s before the Hokuyo wrap)")
    p.add_argument("--drift-ppm", type=float, default=0.0, help="device clock runs this much fast")
    p.add_argument("--pty", action="store_true", help="hokuyo: also serve on a pseudo-terminal (printed), like a USB-ACM device")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@SECONDS",
                   help=f"inject a fault at that time after start; KIND: {', '.join(FAULTS)}")
    p.add_argument("--signal-fault", action="append", default=[], metavar="KIND", choices=FAULTS,
                   help="inject this fault when the process gets SIGUSR1 (repeat: one per signal, in order; "
                        "the last one repeats)")


def main(args: argparse.Namespace) -> int:
    try:
        faults = [parse_fault(f) for f in args.fault]
    except ValueError as e:
        print(f"peopleflow fake-sensor: {e}", file=sys.stderr)
        return 2
    if args.replay is not None and not args.replay.exists():
        print(f"peopleflow fake-sensor: {args.replay}: capture not found", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(args, faults))
    except KeyboardInterrupt:
        return 0


def build(args: argparse.Namespace):
    if args.sensor == "sick":
        from ..fake_sensors.sick import FakeSick

        return FakeSick(args.host, 2111 if args.port is None else args.port, args.protocol,
                        rate=args.rate or 50.0, beams=args.beams or 541, replay=args.replay,
                        loop_replay=not args.once, intensities=args.intensities,
                        start_us=args.start_stamp, drift_ppm=args.drift_ppm, kill_allowed=True)
    from ..fake_sensors.hokuyo import FakeHokuyo

    return FakeHokuyo(args.host, 10940 if args.port is None else args.port, rate=args.rate or 40.0,
                      beams=args.beams or 1081, start_ms=args.start_stamp, drift_ppm=args.drift_ppm,
                      kill_allowed=True)


async def _serve(args: argparse.Namespace, faults) -> int:
    server = build(args)
    try:
        await server.start()
    except OSError as e:
        print(f"peopleflow fake-sensor: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    where = f"tcp://{args.host}:{server.port}"
    if args.pty and args.sensor == "hokuyo":
        where += f" and serial://{server.open_pty()}"
    print(f"fake {args.sensor} listening on {where}", flush=True)
    on_signal = list(args.signal_fault)

    def signalled() -> None:
        if on_signal:
            server.inject(on_signal.pop(0) if len(on_signal) > 1 else on_signal[0])

    if on_signal:
        loop.add_signal_handler(signal.SIGUSR1, signalled)
    tasks = [asyncio.ensure_future(server.run_faults(faults))] if faults else []
    try:
        with stop_signals(stop.set):
            await stop.wait()
    finally:
        for t in tasks:
            t.cancel()
        await server.stop()
        print(f"fake {args.sensor}: {server.stats.scans_sent} scans sent, {server.stats.damaged_sent} damaged, "
              f"{server.stats.garbage_sent} garbage bytes, {server.stats.connections} connections", flush=True)
    return 0


def cli_main(argv: list[str] | None = None) -> int:
    """Entry point of tools/fake_sensor.py: the same command line as `peopleflow fake-sensor`."""
    p = argparse.ArgumentParser(prog="fake_sensor", description="serve a fake SICK or Hokuyo sensor on TCP")
    add_arguments(p)
    return main(p.parse_args(argv))
