"""Live driver service: a SICK or Hokuyo sensor on TCP or serial -> scan messages on the bus.

`peopleflow service <sensor-id> --site SITE` calls `main(ctx, sensor)` for a sensor
whose source is tcp://HOST:PORT or serial://DEVICE. Each decoded scan is stamped
with the device time mapped onto the host clock (ClockSync: minimum-delay fit,
strictly increasing across wrap-arounds, device resets and reconnections) and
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
from typing import Any

from .. import graph, messages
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


class Stamper:
    """Unwrap the device counter, keep the clock fit per device epoch, stamp strictly increasing.

    The fit runs against the host's monotonic clock, and the result is moved onto the
    wall clock (epoch ns) with the wall - monotonic difference of the moment: a step of
    the wall clock (NTP at boot, an operator) then shows at once instead of skewing the
    fit for a whole window. Stamps stay strictly increasing on the wall clock.
    """

    def __init__(self) -> None:
        self.sync = ClockSync()
        self.unwrapper: Unwrapper | None = None
        self.epochs = 0
        self._last: int | None = None

    def stamp(self, s: DeviceScan, wall_minus_mono: int | None = None) -> tuple[int, int]:
        """(stamp_ns on the host wall clock, continuous device time of the scan in ns)."""
        if wall_minus_mono is None:
            wall_minus_mono = time.time_ns() - time.monotonic_ns()
        host_mono = s.host_ns - wall_minus_mono
        if self.unwrapper is None or self.unwrapper.modulus != s.modulus_ns:
            self.unwrapper = Unwrapper(s.modulus_ns)
        sync_dev, new_epoch = self.unwrapper.unwrap(s.sync_device_ns, host_mono)
        if new_epoch:
            # Device restarted (or first scan): its clock has a new offset.
            self.sync.reset()
            self.epochs += 1
        dev = self.unwrapper.follow(s.device_ns)
        t = self.sync.stamp(dev, host_mono, sync_device_ns=sync_dev) + wall_minus_mono
        if self._last is not None and t <= self._last:
            t = self._last + 1
        self._last = t
        return t, dev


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
    stamper = Stamper()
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
                 last_error=st.last_error, device_epochs=stamper.epochs, protocol=client.protocol)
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
