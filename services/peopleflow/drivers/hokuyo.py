"""Hokuyo UTM-30LX / URG / UST (SCIP 2.0 over TCP port 10940 or a serial / USB-ACM device).

Session: QT (stop a stream left running by a previous session), SCIP2.0, VV
(identity), PP (geometry: angles come from AMIN, AMAX, AFRT, ARES), II (state),
BM (laser on), then continuous MD (3-char), ME (with intensities) or MS (2-char)
scans until stopped; QT on the way out. Each scan response's lines are checked;
a damaged or cut-short scan is counted and dropped, and the stream re-synchronises
on the next echo line.
"""

from __future__ import annotations

import time

import numpy as np

from .. import clock
from . import hokuyo_scip as scip
from .common import Client, DeviceScan
from .transport import Transport, TransportError

DEFAULT_PORT = 10940
MS = 1_000_000  # ns per millisecond
MODULUS_NS = scip.TIMESTAMP_MODULUS_MS * MS


class ProtocolError(TransportError):
    """The device refused a command or answered nonsense: end the session and reconnect."""


class HokuyoClient(Client):
    protocol = "scip2"

    def __init__(self, connect, on_scan, on_event=None, options=None):
        super().__init__(connect, on_scan, on_event, options)
        o = self.options
        if o.intensities and o.two_char:
            raise ValueError("Hokuyo: intensities need the 3-character encoding (ME); drop two_char")
        if o.cluster < 1 or o.cluster > 99:
            raise ValueError(f"Hokuyo: cluster {o.cluster}: expected 1..99")
        self._framer = scip.ScipFramer()
        self.params = scip.Params()
        self.request: scip.ScanRequest | None = None
        self.expected_period_s = 0.025

    async def _command(self, t: Transport, text: str, ok: tuple[str, ...] = ("00",),
                       optional: bool = False) -> scip.Response | None:
        """Send a command and wait for the response that echoes it (other blocks are skipped)."""
        await t.write(scip.simple_command(text))
        deadline = time.monotonic() + self.options.command_timeout_s
        while True:
            for lines in self._framer.blocks():
                # The echo may be preceded by leftovers of an earlier stream or by garbage.
                idx = _find_echo(lines, text)
                if idx is None:
                    continue
                resp = scip.parse_response(lines[idx:])
                if resp.status in ok or (text == "SCIP2.0"):
                    return resp
                if optional:
                    return None
                raise ProtocolError(f"{t.name}: {text}: status {resp.status!r}")
            try:
                data, _ = await self._read(t, deadline)
            except TransportError:
                if optional:
                    return None
                raise
            self._framer.feed(data)

    async def _session(self, t: Transport) -> None:
        self._framer = scip.ScipFramer()
        o = self.options
        # A serial device may still be streaming from before: stop it, ignore the answer.
        await self._command(t, "QT", ok=("00",), optional=True)
        await self._command(t, "SCIP2.0", optional=True)
        ident = []
        r = await self._command(t, "VV", optional=True)
        if r is not None:
            try:
                info = scip.parse_info(r.lines)
                ident = [info.get("PROD", ""), info.get("FIRM", ""), "serial " + info.get("SERI", "")]
            except scip.ScipError:
                pass
        self.stats.device = "; ".join(x for x in ident if x.strip())
        r = await self._command(t, "PP")
        assert r is not None
        try:
            self.params = scip.Params.from_info(scip.parse_info(r.lines))
        except scip.ScipError as e:
            raise ProtocolError(f"{t.name}: PP: {e}") from None
        if self.params.scan_rpm:
            self.expected_period_s = 60.0 / self.params.scan_rpm
        r = await self._command(t, "II", optional=True)
        if r is not None:
            try:
                info = scip.parse_info(r.lines)
                self._set_status(info.get("STAT", "") or info.get("LASR", ""))
            except scip.ScipError:
                pass
        await self._command(t, "BM", ok=("00", "02"))
        p = self.params
        start = p.amin if o.start_step < 0 else o.start_step
        end = p.amax if o.end_step < 0 else o.end_step
        cmd = scip.md_command(start, end, max(1, o.cluster), 0, 0, intensity=o.intensities, two_char=o.two_char)
        req = scip.parse_request(cmd.decode().strip())
        assert req is not None
        self.request = req
        await self._command(t, cmd.decode().strip())
        self._stream_start = time.monotonic()
        self._on_event("streaming", t.name)

        c = max(1, req.cluster)
        # A clustered value covers steps [s, s + c): its direction is the middle.
        angle_min = p.angle(req.start + (c - 1) / 2.0)
        angle_inc = p.angle(c) - p.angle(0)
        prefix = req.prefix
        host_mono_ns = clock.monotonic_ns()
        while True:
            for lines in self._framer.blocks():
                self._scan_block(lines, prefix, req, angle_min, angle_inc, host_mono_ns)
            data, host_mono_ns = await self._read(t, self._stream_deadline())
            self._framer.feed(data)

    def _scan_block(self, lines: list[bytes], prefix: str, req: scip.ScanRequest, angle_min: float,
                    angle_inc: float, host_mono_ns: int) -> None:
        idx = _find_echo(lines, prefix, command=False)
        if idx is None:
            self.stats.garbage_bytes += sum(len(x) + 1 for x in lines) + 1
            return
        k = lines[idx].find(prefix.encode())
        if idx or k:
            # Something came before this scan's echo: a scan cut short (it starts with
            # its own echo) or garbage.
            before = [*lines[:idx], lines[idx][:k]]
            if any(x.startswith(req.command.encode()) for x in before):
                self.stats.damaged += 1
            else:
                self.stats.garbage_bytes += sum(len(x) + 1 for x in before) - 1
            lines = [lines[idx][k:], *lines[idx + 1 :]]
        resp = scip.parse_response(lines)
        if resp.status != "99":
            if resp.status == "00":
                return  # the acknowledgement of our MD, repeated: nothing to decode
            self._set_status(f"scan status {resp.status}")
            self._on_event("error", f"scan status {resp.status}")
            return
        try:
            s = scip.decode_scan(resp, req)
        except scip.ScipError as e:
            self.stats.damaged += 1
            self._on_event("damaged", str(e))
            return
        if self.stats.device_status.startswith("scan status"):
            self._set_status("ok")
        p = self.params
        self._emit(DeviceScan(
            host_mono_ns=host_mono_ns,
            device_ns=s.timestamp_ms * MS,
            sync_device_ns=s.timestamp_ms * MS,
            modulus_ns=MODULUS_NS,
            angle_min=angle_min,
            angle_increment=angle_inc,
            ranges=scip.ranges_m(s.distances, p),
            intensities=None if s.intensities is None else s.intensities.astype(np.float32),
            range_min=p.dmin / 1000.0,
            range_max=p.dmax / 1000.0,
            scan_time=p.scan_time,
            counter=None,
            device_status=self.stats.device_status,
        ))

    def _set_status(self, text: str) -> None:
        if text != self.stats.device_status:
            self.stats.device_status = text
            self._on_event("status", text)

    async def _goodbye(self, t: Transport) -> None:
        await t.write(scip.simple_command("QT"))

    def _partial_frame(self) -> bool:
        partial = self.request is not None and self.request.prefix.encode() in self._framer.buf
        self._framer.clear()
        return partial


def _find_echo(lines: list[bytes], text: str, command: bool = True) -> int | None:
    """Index of the line holding the echo `text` and followed by a status line, else None.

    Command echoes must end the line (garbage may precede them); scan echoes carry a
    remaining-count after the prefix.
    """
    key = text.encode()

    def hit(i: int) -> bool:
        line = lines[i]
        if not (line.endswith(key) if command else key in line):
            return False
        return i + 1 >= len(lines) or len(lines[i + 1]) in (1, 3)

    # The last one: a scan cut short is followed, in the same block, by the next one.
    for i in range(len(lines) - 1, -1, -1):
        if hit(i):
            return i
    return None
