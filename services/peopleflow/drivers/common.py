"""What both live drivers share: the decoded scan record, counters, options, and the
connect / session / back-off loop with stall detection."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import coerce, field_types
from .transport import Transport, TransportError


@dataclass
class DeviceScan:
    """One scan as a driver decoded it, before the clock mapping."""

    host_mono_ns: int  # host monotonic clock (time.monotonic_ns) when the telegram's last bytes arrived
    device_ns: int  # device time of the scan, ns, raw (wraps at modulus_ns)
    sync_device_ns: int  # device time closest to the transmission (paired with host_mono_ns)
    modulus_ns: int
    angle_min: float  # rad, sensor frame
    angle_increment: float
    ranges: np.ndarray  # float32 metres, NaN = no return
    intensities: np.ndarray | None
    range_min: float
    range_max: float
    scan_time: float  # s per revolution
    counter: int | None = None  # device scan counter, if any
    device_status: str = ""


@dataclass
class DriverStats:
    scans: int = 0  # decoded scans handed on
    damaged: int = 0  # bad checksum, cut short, undecodable: dropped
    garbage_bytes: int = 0  # bytes skipped while re-synchronising
    connects: int = 0
    reconnects: int = 0  # successful connections after the first
    disconnects: int = 0  # sessions that ended in an error (drop, stall, protocol)
    stalls: int = 0  # sessions ended because no scan arrived in time
    connected: bool = False
    device: str = ""  # model / firmware / serial as the device reports them
    device_status: str = ""
    last_error: str = ""


@dataclass
class DriverOptions:
    """Per-sensor driver settings: site file `[driver]` defaults and `[driver.<sensor-id>]`."""

    stall_timeout_s: float = 0.0  # 0: derived from the scan rate (10 periods, at least 1 s)
    first_scan_timeout_s: float = 15.0
    command_timeout_s: float = 3.0
    connect_timeout_s: float = 3.0
    backoff_min_s: float = 0.2
    backoff_max_s: float = 5.0
    intensities: bool = False
    # SICK: change scan frequency / resolution only when set (0 = leave the device as it is).
    scan_frequency_hz: float = 0.0
    resolution_deg: float = 0.0
    # Hokuyo: step range (-1 = AMIN / AMAX from PP), cluster, 2-character encoding (MS).
    start_step: int = -1
    end_step: int = -1
    cluster: int = 1
    two_char: bool = False
    baudrate: int = 115200
    # Bus QoS of the scans: best effort by default (live path, lowest latency: under
    # congestion the oldest are dropped); true makes the publisher block instead.
    reliable: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_params(cls, params: dict[str, Any], sensor_id: str) -> DriverOptions:
        merged = {k: v for k, v in params.items() if not isinstance(v, dict)}
        own = params.get(sensor_id)
        if isinstance(own, dict):
            merged.update(own)
        known = field_types(cls)
        kwargs: dict[str, Any] = {}
        for k, v in merged.items():
            if k in known:
                # the site file's rules: TOML has real booleans and numbers, nothing is guessed
                try:
                    kwargs[k] = coerce(v, known[k])
                except ValueError as e:
                    raise ValueError(f"[driver] {k}: {e}") from None
        return cls(**kwargs, extra={k: v for k, v in merged.items() if k not in known})


class StallError(TransportError):
    """No scan arrived within the stall timeout."""


ScanCallback = Callable[[DeviceScan], None]
EventCallback = Callable[[str, str], None]  # (kind, text): "connected", "disconnected", "error", "status"


class Client:
    """Connect, run a protocol session, and on any failure reconnect with back-off, forever.

    Subclasses implement `_session(transport)` (set-up, then stream) and may override
    `_goodbye(transport)` (polite stop). `run(stop)` returns once `stop` is set.
    """

    protocol = "?"

    def __init__(self, connect: Callable[[], Awaitable[Transport]], on_scan: ScanCallback,
                 on_event: EventCallback | None = None, options: DriverOptions | None = None):
        self._connect = connect
        self._on_scan = on_scan
        self._on_event = on_event or (lambda kind, text: None)
        self.options = options or DriverOptions()
        self.stats = DriverStats()
        self._last_scan_mono = 0.0
        self._session_scans = 0
        self._stream_start = 0.0
        self.expected_period_s = 0.05

    # -- hooks for subclasses --------------------------------------------

    async def _session(self, transport: Transport) -> None:
        raise NotImplementedError

    async def _goodbye(self, transport: Transport) -> None:
        return None

    def _partial_frame(self) -> bool:
        """True if the session ended with a telegram half received (counted as damaged)."""
        return False

    # -- helpers -----------------------------------------------------------

    @property
    def stall_timeout(self) -> float:
        if self.options.stall_timeout_s > 0:
            return self.options.stall_timeout_s
        return max(1.0, 10.0 * self.expected_period_s)

    def _emit(self, scan: DeviceScan) -> None:
        self._last_scan_mono = time.monotonic()
        self._session_scans += 1
        self.stats.scans += 1
        self._on_scan(scan)

    async def _read(self, transport: Transport, deadline: float | None) -> tuple[bytes, int]:
        """Next chunk; StallError if the deadline (monotonic) passes first."""
        timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            data, host_mono_ns = await asyncio.wait_for(transport.read(), timeout)
        except TimeoutError:
            raise StallError(f"{transport.name}: no data for {timeout:.1f} s") from None
        if not data:
            raise TransportError(f"{transport.name}: connection closed by the device")
        return data, host_mono_ns

    def _stream_deadline(self) -> float:
        # A device may take seconds to spin up after "start measuring": the first scan
        # of a session gets a longer allowance than the gaps between later ones.
        if not self._session_scans:
            return self._stream_start + max(self.stall_timeout, self.options.first_scan_timeout_s)
        return self._last_scan_mono + self.stall_timeout

    # -- the loop ------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        delay = self.options.backoff_min_s
        while not stop.is_set():
            try:
                transport = await self._connect()
            except TransportError as e:
                self._note_error(str(e))
                await _sleep_or_stop(stop, delay)
                delay = min(delay * 2, self.options.backoff_max_s)
                continue
            self.stats.connects += 1
            if self.stats.connects > 1:
                self.stats.reconnects += 1
            self.stats.connected = True
            self._session_scans = 0
            self._stream_start = time.monotonic()
            self._on_event("connected", transport.name)
            session = asyncio.ensure_future(self._session(transport))
            stopper = asyncio.ensure_future(stop.wait())
            try:
                await asyncio.wait({session, stopper}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopper.cancel()
            if not session.done():
                session.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await session
                with contextlib.suppress(asyncio.TimeoutError, Exception):
                    await asyncio.wait_for(self._goodbye(transport), 1.0)
                await transport.close()
                self.stats.connected = False
                self._on_event("disconnected", "stopped")
                return
            exc = session.exception() if not session.cancelled() else None
            await transport.close()
            self.stats.connected = False
            self.stats.disconnects += 1
            if self._partial_frame():
                self.stats.damaged += 1
            if isinstance(exc, StallError):
                self.stats.stalls += 1
            if exc is None:
                text = f"{transport.name}: session ended"
            elif isinstance(exc, OSError):
                text = str(exc)
            else:  # a decoding surprise or a bug: say what it was, then carry on
                text = f"{transport.name}: {type(exc).__name__}: {exc}"
            self._note_error(text)
            self._on_event("disconnected", self.stats.last_error)
            # A session that delivered scans was healthy: retry quickly. Otherwise back off.
            if self._session_scans:
                delay = self.options.backoff_min_s
            await _sleep_or_stop(stop, delay)
            if not self._session_scans:
                delay = min(delay * 2, self.options.backoff_max_s)

    def _note_error(self, text: str) -> None:
        self.stats.last_error = text
        self._on_event("error", text)


async def _sleep_or_stop(stop: asyncio.Event, seconds: float) -> None:
    with contextlib.suppress(asyncio.TimeoutError):
        await asyncio.wait_for(stop.wait(), seconds)
