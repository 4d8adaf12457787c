"""CPU use of the live drivers at full rate: SICK LMS1xx 50 Hz x 541 beams (CoLa-B and CoLa-A),
Hokuyo UTM-30LX 40 Hz x 1081 beams (MD, 3-char). Target: under 5 % of one core each.

Each driver runs as its own process, exactly as `peopleflow service` runs it (bus session,
status heartbeat, publishing every scan to a subscriber in this process), against a fake
sensor process. The driver process measures its own CPU time (all threads, zenoh's
included) with time.process_time() over a window after a warm-up. `scans` counts the
window; `rx_total` is what the subscriber here received over the whole run (warm-up too).

    .venv/bin/python tools/bench_drivers.py [--seconds 10] [--only sick-cola-b ...]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CASES = {
    # name: (fake-sensor arguments, site sensor table)
    "sick-cola-b": (["sick", "--protocol", "cola-b", "--rate", "50", "--beams", "541"],
                    {"model": "sick_lms1xx", "protocol": "cola-b"}),
    "sick-cola-a": (["sick", "--protocol", "cola-a", "--rate", "50", "--beams", "541"],
                    {"model": "sick_lms1xx", "protocol": "cola-a"}),
    "hokuyo-md": (["hokuyo", "--rate", "40", "--beams", "1081"], {"model": "hokuyo_utm30lx"}),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def site_raw(site: str, port: int, sensor: dict) -> dict:
    return {"site": {"name": site}, "sensor": [{"id": "laser", "source": f"tcp://127.0.0.1:{port}", **sensor}]}


# ------------------------------------------------------------------ the driver process


def child(args: argparse.Namespace) -> int:
    from peopleflow.config import parse_site
    from peopleflow.services import base, driver

    site = parse_site(json.loads(args.site_json), None)
    sensor = site.sensors[0]
    out: dict = {}

    async def main(ctx: base.ServiceContext) -> int:
        loop = asyncio.get_running_loop()

        def mark(name: str) -> None:
            out[name] = (time.process_time(), time.monotonic(), int(ctx.counters.get("scans", 0)))

        loop.call_later(args.warmup, mark, "start")
        loop.call_later(args.warmup + args.seconds, lambda: (mark("end"), ctx.stopping.set()))
        rc = await driver.main(ctx, sensor)
        out["counters"] = {k: ctx.counters.get(k) for k in ("damaged", "reconnects", "jitter_ms", "drift_ppm")}
        return rc

    base.run_service(site, sensor.id, main)
    (c0, w0, s0), (c1, w1, s1) = out["start"], out["end"]
    print(json.dumps({"cpu_s": c1 - c0, "wall_s": w1 - w0, "scans": s1 - s0, **out["counters"]}), flush=True)
    return 0


# ------------------------------------------------------------------ the harness


async def run_case(name: str, seconds: float, warmup: float) -> dict:
    from peopleflow.bus import ENV_ENDPOINT, Bus
    from peopleflow.config import parse_site

    fake_args, sensor = CASES[name]
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env[ENV_ENDPOINT] = endpoint
    os.environ[ENV_ENDPOINT] = endpoint
    site_name = f"bench{uuid.uuid4().hex[:8]}"
    raw = site_raw(site_name, port, sensor)
    fake = subprocess.Popen([sys.executable, str(REPO / "tools" / "fake_sensor.py"), *fake_args, "--port", str(port)],
                            env=env, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    drv = None
    received = 0
    try:
        await asyncio.to_thread(fake.stdout.readline)  # "listening on ..."
        async with Bus(parse_site(raw, None), "bench", listen=True) as bus:
            sub = bus.subscribe(bus.keys.scan("laser"))

            async def count() -> None:
                nonlocal received
                async for batch in sub.batches():
                    received += len(batch)

            counter = asyncio.ensure_future(count())
            drv = subprocess.Popen([sys.executable, __file__, "--child", "--site-json", json.dumps(raw),
                                    "--seconds", str(seconds), "--warmup", str(warmup)],
                                   env=env, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL, text=True)
            out, _ = await asyncio.to_thread(drv.communicate, timeout=seconds + warmup + 60)
            counter.cancel()
    finally:
        for p in (fake, drv):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"{name}: the driver process printed no result")
    res = json.loads(lines[-1])
    res["received"] = received
    return res


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measurement window per driver (default 10)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (connect, first fit)")
    p.add_argument("--only", nargs="*", choices=list(CASES), help="run only these cases")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--site-json", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return child(args)
    print(f"{'driver':<13}{'scans':>7}{'rx_total':>9}{'rate_hz':>9}{'cpu_s':>8}{'wall_s':>8}{'cpu_%core':>11}"
          f"{'damaged':>9}{'jitter_ms':>11}  target < 5 %")
    worst = 0.0
    for name in args.only or CASES:
        r = asyncio.run(run_case(name, args.seconds, args.warmup))
        pct = 100.0 * r["cpu_s"] / r["wall_s"]
        worst = max(worst, pct)
        print(f"{name:<13}{r['scans']:>7}{r['received']:>9}{r['scans'] / r['wall_s']:>9.1f}{r['cpu_s']:>8.2f}{r['wall_s']:>8.2f}"
              f"{pct:>10.2f}%{r['damaged']:>9}{r['jitter_ms'] or 0:>11.3f}  {'ok' if pct < 5 else 'OVER'}",
              flush=True)
    return 0 if worst < 5.0 else 1


if __name__ == "__main__":
    sys.exit(main())
