"""SICK LMS1xx / TiM (CoLa-A or CoLa-B over TCP, port 2111): asyncio client.

Session: log in (SetAccessMode 3), read identity and device state, optionally set
scan frequency / resolution and the scan data content, start measuring, subscribe
to LMDscandata, then decode every telegram that arrives. Anything unexpected
(connection drop, stall, login refused) ends the session; `Client.run` reconnects
with back-off. Damaged telegrams are counted and skipped by the framer, which
re-synchronises on the next frame.
"""

from __future__ import annotations

import contextlib
import time

from .. import clock
from . import sick_cola as cola
from .common import Client, DeviceScan
from .transport import Transport, TransportError

DEFAULT_PORT = 2111
US = 1000  # ns per microsecond
MODULUS_NS = (1 << 32) * US  # the device's microsecond counters are 32 bits
RANGE_MIN_M = 0.01
RANGE_MAX_M = {"sick_lms1xx": 20.0}
REPLY = {"sMN": "sAN", "sRN": "sRA", "sWN": "sWA", "sEN": "sEA"}


class ProtocolError(TransportError):
    """The device refused or answered nonsense: end the session and reconnect."""


class SickClient(Client):
    def __init__(self, connect, on_scan, on_event=None, options=None, protocol: str = "cola-a",
                 range_max: float = 20.0):
        super().__init__(connect, on_scan, on_event, options)
        if protocol not in ("cola-a", "cola-b"):
            raise ValueError(f"unknown SICK protocol {protocol!r}")
        self.protocol = protocol
        self.binary = protocol == "cola-b"
        o = self.options
        if (o.scan_frequency_hz > 0) != (o.resolution_deg > 0):
            raise ValueError("SICK: set scan_frequency_hz and resolution_deg together (e.g. 50 and 0.5)")
        self.range_max = range_max
        self.expected_period_s = 0.02
        self._framer: cola.ColaBFramer | cola.ColaAFramer = cola.make_framer(self.binary)

    # -- helpers ------------------------------------------------------------

    async def _send(self, t: Transport, method: str, name: str, args=()) -> None:
        await t.write(cola.command(method, name, args, self.binary))

    def _sync_counters(self) -> None:
        self.stats.damaged += self._framer.damaged - self._seen_damaged
        self.stats.garbage_bytes += self._framer.garbage_bytes - self._seen_garbage
        self._seen_damaged = self._framer.damaged
        self._seen_garbage = self._framer.garbage_bytes

    def _handle(self, payload: bytes, host_mono_ns: int) -> cola.Reply | None:
        """A scan is decoded and emitted; anything else is returned as a Reply."""
        if cola.is_scandata(payload):
            try:
                t = cola.decode_scandata(payload, self.binary)
            except cola.ColaError as e:
                self.stats.damaged += 1
                self._on_event("damaged", str(e))
                return None
            self._emit(self._to_scan(t, host_mono_ns))
            return None
        return cola.parse_reply(payload, self.binary)

    def _to_scan(self, t: cola.ScanTelegram, host_mono_ns: int) -> DeviceScan:
        d = t.dist1
        rssi = t.intensities() if self.options.intensities or t.rssi1 is not None else None
        status = t.status_text
        if status != self.stats.device_status:
            self.stats.device_status = status
            self._on_event("status", status)
        freq = t.scan_frequency_hz
        if freq > 0:
            self.expected_period_s = 1.0 / freq
        return DeviceScan(
            host_mono_ns=host_mono_ns,
            device_ns=t.time_since_startup_us * US,
            sync_device_ns=t.time_of_transmission_us * US,
            modulus_ns=MODULUS_NS,
            angle_min=d.angle_min,
            angle_increment=d.angle_increment,
            ranges=t.ranges_m(),
            intensities=rssi,
            range_min=RANGE_MIN_M,
            range_max=self.range_max,
            scan_time=1.0 / freq if freq > 0 else 0.0,
            counter=t.scan_counter,
            device_status=status,
        )

    async def _request(self, t: Transport, method: str, name: str, args=(), optional: bool = False) -> cola.Reply | None:
        """Send a command and wait for its answer; scans arriving meanwhile are handled."""
        await self._send(t, method, name, args)
        want = REPLY[method]
        deadline = time.monotonic() + self.options.command_timeout_s
        host_mono_ns = clock.monotonic_ns()
        while True:
            # Frames already buffered first: a reply and scans can share one chunk.
            for payload in self._framer.frames():
                r = self._handle(payload, host_mono_ns)
                if r is None:
                    continue
                if r.name == name and r.method == want:
                    self._sync_counters()
                    return r
                if r.method == "sFA":
                    self._sync_counters()
                    if optional:
                        return None
                    raise ProtocolError(f"{method} {name}: device error {r.text()!r}")
            self._sync_counters()
            data, host_mono_ns = await self._read(t, deadline)
            self._framer.feed(data)

    # -- session --------------------------------------------------------------

    async def _session(self, t: Transport) -> None:
        self._framer = cola.make_framer(self.binary)
        self._seen_damaged = self._seen_garbage = 0
        o = self.options

        r = await self._request(t, "sMN", "SetAccessMode", [("B", cola.LOGIN_LEVEL), ("I", cola.LOGIN_PASSWORD)])
        if r is None or r.ints("B")[0] != 1:
            raise ProtocolError(f"{t.name}: login (SetAccessMode 3) refused")
        ident = []
        r = await self._request(t, "sRN", "DeviceIdent", optional=True)
        if r is not None:
            ident.append(" ".join(_printable(x) for x in r.strings()))
        r = await self._request(t, "sRN", "FirmwareVersion", optional=True)
        if r is not None:
            ident.append("firmware " + " ".join(_printable(x) for x in r.strings()))
        self.stats.device = "; ".join(x for x in ident if x)
        r = await self._request(t, "sRN", "SCdevicestate", optional=True)
        if r is not None:
            with contextlib.suppress(cola.ColaError):
                state = {0: "busy", 1: "ready", 2: "error"}.get(r.ints("B")[0], "unknown")
                if state != "ready":
                    self.stats.device_status = f"device state {state}"
                    self._on_event("status", self.stats.device_status)

        if o.scan_frequency_hz > 0 and o.resolution_deg > 0:
            r = await self._request(t, "sMN", "mLMPsetscancfg", [
                ("I", round(o.scan_frequency_hz * 100)), ("h", 1), ("I", round(o.resolution_deg * 10000)),
                ("i", -450000), ("i", 2250000)])
            if r is not None and r.ints("B")[0] != 0:
                raise ProtocolError(f"{t.name}: scan configuration refused (code {r.ints('B')[0]})")
        if o.intensities or o.scan_frequency_hz > 0:
            await self._request(t, "sWN", "LMDscandatacfg", [
                ("B", 1), ("B", 0), ("B", 1 if o.intensities else 0), ("B", 1), ("B", 0), ("H", 0),
                ("B", 0), ("B", 0), ("B", 0), ("B", 1), ("h", 1)], optional=True)
        await self._request(t, "sMN", "LMCstartmeas", optional=True)
        await self._request(t, "sMN", "Run", optional=True)
        await self._request(t, "sEN", "LMDscandata", [("B", 1)])
        self._stream_start = time.monotonic()
        self._on_event("streaming", t.name)

        host_mono_ns = clock.monotonic_ns()
        while True:
            for payload in self._framer.frames():
                r = self._handle(payload, host_mono_ns)
                if r is not None and r.method == "sFA":
                    self._on_event("error", f"device error {r.text()!r}")
            self._sync_counters()
            data, host_mono_ns = await self._read(t, self._stream_deadline())
            self._framer.feed(data)

    async def _goodbye(self, t: Transport) -> None:
        # Unsubscribe and stop the measurement we started; answers are not awaited.
        await self._send(t, "sEN", "LMDscandata", [("B", 0)])
        await self._send(t, "sMN", "LMCstopmeas")

    def _partial_frame(self) -> bool:
        partial = self._framer.pending_telegram()
        self._framer.clear()
        return partial


def _printable(text: str) -> str:
    return "".join(ch if 32 <= ord(ch) < 127 else " " for ch in text).strip()
