"""Live driver service: a SICK or Hokuyo sensor on TCP or serial -> scan messages on the bus.

`peopleflow service <sensor-id> --site SITE` calls `main(ctx, sensor)` for a sensor
whose source is tcp://HOST:PORT or serial://DEVICE. Each decoded scan is stamped
with the device time mapped onto the host clock (ClockSync: minimum-delay fit against
the monotonic clock, put on the wall clock by an anchor; strictly increasing across
wrap-arounds, device resets, reconnections and steps of the wall clock) and
published best-effort (low latency) on `pf/<site>/sensor/<id>/scan`. `seq` grows by
one per published scan and is never reset. Counters (scans, damaged, reconnects,
offset_ms, drift_ppm, jitter_ms, device status, ...) go out in the service status.

Optional settings, in the site file:

    [driver]            # defaults for every live sensor
    stall_timeout_s = 2.0
    reliable = false    # scans best effort (default): lowest latency, dropped under congestion
    [driver.hokuyo]     # one sensor (its id)
    intensities = true
    cluster = 1
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

from .. import clock, graph, messages
from ..algorithms.clock_sync import ClockSync, Unwrapper
from ..config import Sensor
from ..drivers.common import Client, DeviceScan, DriverOptions
from ..drivers.hokuyo import DEFAULT_PORT as HOKUYO_PORT
from ..drivers.hokuyo import HokuyoClient
from ..drivers.sick import DEFAULT_PORT as SICK_PORT
from ..drivers.sick import SickClient
from ..drivers.transport import connector
from .base import ServiceContext

COUNTER_PERIOD_S = 0.5


# wall - monotonic moving by more than this (plus NTP's largest slew over the time between two
# scans) is a step of the wall clock (NTP at boot, an operator), not the clock being slewed
WALL_STEP_NS = 1_000_000_000
MAX_SLEW = 1e-3
# After a step back the stamps run ahead of the wall clock (they may not go back); they catch
# up at ntpd's largest slew, so scan intervals shrink by at most 0.05 % meanwhile.
CATCH_UP = 500e-6


def wall_minus_mono() -> int:
    """The host's wall clock minus its monotonic clock, now (ns)."""
    return clock.time_ns() - clock.monotonic_ns()


class Stamper:
    """Unwrap the device counter, keep the clock fit per device epoch, stamp strictly increasing.

    Receive times are on the host's monotonic clock and the fit runs against it; the
    result goes onto the wall clock (epoch ns) with an anchor, wall - monotonic of the
    moment (`wall_minus_mono`, injectable). A step of the wall clock is a new clock epoch,
    reported once: a step forward is followed at once; a step back cannot be (stamps
    must keep increasing), so the stamps carry on at the monotonic clock's pace, ahead
    of the wall clock by the step, and catch up at CATCH_UP (or at the next step forward).
    """

    def __init__(self, wall_minus_mono: Callable[[], int] = wall_minus_mono,
                 report: Callable[[str], None] | None = None) -> None:
        # In a soak (clock.py) data time runs SCALE times faster but the network's jitter does
        # not: the fit's window and buckets, which are about how many scans it sees, and the
        # unwrapper's tolerance, which is about jitter, scale with it (1 on a real site).
        self.sync = ClockSync(window_s=120.0 * clock.SCALE, bucket_s=0.5 * clock.SCALE, min_span_s=10.0 * clock.SCALE)
        self.unwrapper: Unwrapper | None = None
        self.epochs = 0  # of the device clock
        self.wall_steps = 0  # of the host's wall clock
        self._wall_minus_mono = wall_minus_mono
        self._report = report or (lambda line: None)
        self._seen: tuple[int, int] | None = None  # (wall - monotonic, monotonic) at the last scan
        self._lead = 0.0  # ns the stamps are ahead of the wall clock, after a step back
        self._last: int | None = None

    @property
    def lead_ms(self) -> float:
        return self._lead / 1e6

    def stamp(self, s: DeviceScan) -> tuple[int, int]:
        """(stamp_ns on the host wall clock, continuous device time of the scan in ns)."""
        host_mono = s.host_mono_ns
        anchor = self._anchor(host_mono)
        if self.unwrapper is None or self.unwrapper.modulus != s.modulus_ns:
            self.unwrapper = Unwrapper(s.modulus_ns, tolerance_ns=int(250e6 * clock.SCALE))
        sync_dev, new_epoch = self.unwrapper.unwrap(s.sync_device_ns, host_mono)
        if new_epoch:
            # Device restarted (or first scan): its clock has a new offset.
            self.sync.reset()
            self.epochs += 1
        dev = self.unwrapper.follow(s.device_ns)
        t = self.sync.stamp(dev, host_mono, sync_device_ns=sync_dev) + anchor
        if self._last is not None and t <= self._last:
            t = self._last + 1
        self._last = t
        return t, dev

    def _anchor(self, host_mono: int) -> int:
        """wall - monotonic for this scan's stamp: the wall clock's, plus the lead left by a step back."""
        now = self._wall_minus_mono()
        if self._seen is not None:
            seen, seen_mono = self._seen
            elapsed = max(0, host_mono - seen_mono)
            jump = now - seen
            if abs(jump) > WALL_STEP_NS + MAX_SLEW * elapsed:
                self._wall_step(jump)
            else:
                self._lead = max(0.0, self._lead - CATCH_UP * elapsed)
        self._seen = (now, host_mono)
        return now + round(self._lead)

    def _wall_step(self, jump: int) -> None:
        self.wall_steps += 1
        # forward: the lead (if any) is paid back first; back: the stamps keep their pace
        self._lead = max(0.0, self._lead - jump)
        way = "back" if jump < 0 else "forward"
        if self._lead > 0:
            then = f"scan stamps carry on {self._lead / 1e9:.3f} s ahead of it and catch up at {CATCH_UP:.2%}"
        else:
            then = "scan stamps follow it"
        self._report(f"the host's wall clock stepped {way} by {abs(jump) / 1e9:.3f} s: {then}")


def make_client(sensor: Sensor, options: DriverOptions, on_scan, on_event) -> Client:
    if sensor.kind == "tcp":
        default_port = SICK_PORT if sensor.model == "sick_lms1xx" else HOKUYO_PORT
        connect = connector("tcp", host=sensor.host, port=sensor.port or default_port,
                            timeout=options.connect_timeout_s)
    elif sensor.kind == "serial":
        connect = connector("serial", path=sensor.path, baudrate=options.baudrate, timeout=options.connect_timeout_s)
    else:
        raise ValueError(f"sensor {sensor.id!r}: source {sensor.source!r} is not a live source")
    if sensor.model == "sick_lms1xx":
        if sensor.kind != "tcp":
            raise ValueError(f"sensor {sensor.id!r}: SICK LMS1xx is driven over tcp:// only")
        return SickClient(connect, on_scan, on_event, options, protocol=sensor.protocol,
                          range_max=sensor.range_max)
    if sensor.model == "hokuyo_utm30lx":
        return HokuyoClient(connect, on_scan, on_event, options)
    raise ValueError(f"sensor {sensor.id!r}: no live driver for model {sensor.model!r}")


async def main(ctx: ServiceContext, sensor: Sensor) -> int:
    stamper = Stamper(report=lambda line: ctx.report(f"{sensor.id}: {line}"))
    state: dict[str, Any] = {"seq": 0, "last_counters": 0.0}
    client: Client

    def update_counters(force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - state["last_counters"] < COUNTER_PERIOD_S:
            return
        state["last_counters"] = now
        st = client.stats
        c = ctx.counters
        c.update(scans=state["seq"], decoded=st.scans, damaged=st.damaged, garbage_bytes=st.garbage_bytes,
                 connects=st.connects, reconnects=st.reconnects, disconnects=st.disconnects, stalls=st.stalls,
                 connected=st.connected, device=st.device, device_status=st.device_status,
                 last_error=st.last_error, device_epochs=stamper.epochs, protocol=client.protocol,
                 wall_clock_steps=stamper.wall_steps, wall_lead_ms=round(stamper.lead_ms, 3))
        for key, value in (("offset_ms", stamper.sync.offset_ms), ("drift_ppm", stamper.sync.drift_ppm),
                           ("jitter_ms", stamper.sync.jitter_ms)):
            if not math.isnan(value):
                c[key] = round(value, 4)

    def on_scan(s: DeviceScan) -> None:
        stamp_ns, dev_ns = stamper.stamp(s)
        fields: dict[str, Any] = dict(
            sensor=sensor.id, angle_min=float(s.angle_min), angle_increment=float(s.angle_increment),
            range_min=float(s.range_min), range_max=float(s.range_max), scan_time=float(s.scan_time),
            ranges=messages.f32_bytes(s.ranges), device_stamp_ns=int(dev_ns),
        )
        if s.intensities is not None:
            fields["intensities"] = messages.f32_bytes(s.intensities)
        msg = messages.make("scan", sensor.id, state["seq"], stamp_ns, **fields)
        try:
            pub.put(msg)
        except Exception as e:  # a bus hiccup must not stop the sensor loop
            ctx.count("publish_errors")
            ctx.report(f"{sensor.id}: publish failed: {e}")
            return
        state["seq"] += 1
        update_counters()

    def on_event(kind: str, text: str) -> None:
        # The status message says what the driver is doing now; base publishes it every second.
        if kind in ("error", "damaged"):
            ctx.report(f"{sensor.id}: {text}")
            ctx.message = text
        elif kind == "connected":
            ctx.report(f"{sensor.id}: connected to {text}")
            ctx.message = f"connected to {text}"
        elif kind == "streaming":
            ctx.message = f"streaming from {text}"
        elif kind == "status":
            ctx.report(f"{sensor.id}: device status: {text}")
            ctx.message = f"device status: {text}"
        elif kind == "disconnected":
            ctx.message = f"disconnected: {text}"
        update_counters(force=True)

    try:
        options = DriverOptions.from_params(ctx.site.params("driver"), sensor.id)
        client = make_client(sensor, options, on_scan, on_event)
        pub = ctx.bus.publisher(ctx.keys.scan(sensor.id), reliable=options.reliable)
    except ValueError as e:
        ctx.report(f"{ctx.site.path or ctx.site.name}: {e}")
        ctx.set_state("error", str(e))
        return 2
    update_counters(force=True)
    ctx.announce()

    stop = ctx.stopping
    timer = None
    if ctx.options.duration:
        timer = asyncio.get_running_loop().call_later(ctx.options.duration, stop.set)

    async def refresh() -> None:
        # Counters also move without scans (reconnects, stalls): keep the status current.
        while True:
            await asyncio.sleep(COUNTER_PERIOD_S)
            update_counters(force=True)

    refresher = asyncio.ensure_future(refresh())
    try:
        await client.run(stop)
    finally:
        refresher.cancel()
        if timer is not None:
            timer.cancel()
        update_counters(force=True)
    # Stopped on request: tell downstream stages the stream is over, as a replayer does.
    ctx.end(graph.scan_stream(sensor.id), state["seq"] - 1)
    return 0
