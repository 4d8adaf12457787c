"""A fake Hokuyo UTM-30LX speaking SCIP 2.0, on TCP or a pseudo-terminal, with fault injection.

Built from the SCIP 2.0 specification: SCIP2.0, VV, PP, II, BM, QT, RS, TM, MD / ME /
MS continuous scans (3-char, 3-char + intensity, 2-char), per-line checksums, 64-char
data lines (values straddle line ends), and a 24-bit millisecond time stamp that can
be started just before its wrap-around (`start_ms`).
"""

from __future__ import annotations

import asyncio

import numpy as np

from ..drivers import hokuyo_scip as scip
from .common import Conn, DeviceClock, FakeServer, Ticker


class FakeHokuyo(FakeServer):
    label = "hokuyo"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, rate: float = 40.0, beams: int = 1081,
                 start_ms: int = 0, drift_ppm: float = 0.0, kill_allowed: bool = False):
        super().__init__(host, port, rate, beams, kill_allowed)
        n = max(2, int(beams))
        self.params = scip.Params(
            model="UTM-30LX(Hokuyo Automatic Co.,Ltd.)", dmin=23, dmax=60000, ares=1440,
            amin=0, amax=n - 1, afrt=(n - 1) // 2, scan_rpm=round(rate * 60),
        )
        self.clock = DeviceClock(1000.0, scip.TIMESTAMP_MODULUS_MS, start_ms, drift_ppm)
        self.laser_on = False
        # Raw values of the scans sent, by device time stamp (tests compare what the driver got).
        self.sent: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        self.record = False

    def power_cycle(self) -> None:
        self.clock.reset(0)
        self.laser_on = False

    def on_connect(self, conn: Conn) -> None:
        conn.inbuf = bytearray()

    def handle(self, conn: Conn, data: bytes) -> None:
        if not hasattr(conn, "inbuf"):
            conn.inbuf = bytearray()
        conn.inbuf += data.replace(b"\r", b"\n")
        while True:
            i = conn.inbuf.find(b"\n")
            if i < 0:
                return
            line = bytes(conn.inbuf[:i]).decode("latin-1")
            del conn.inbuf[: i + 1]
            if line:
                self._command(conn, line)

    def _answer(self, conn: Conn, echo: str, status: str, body: bytes = b"") -> None:
        conn.write(echo.encode("latin-1") + b"\n" + scip.status_line(status) + body + b"\n")

    def _stop_stream(self, conn: Conn) -> None:
        if conn.streaming is not None:
            conn.streaming.cancel()
            conn.streaming = None

    def _command(self, conn: Conn, line: str) -> None:
        cmd = line.split(";", 1)[0]
        self.stats.commands.append(cmd)
        if cmd == "SCIP2.0":
            self._answer(conn, line, "00")
        elif cmd == "VV":
            body = b"".join(scip.info_line(k, v) for k, v in (
                ("VEND", "Hokuyo Automatic Co.,Ltd."), ("PROD", "SOKUIKI Sensor TOP-URG UTM-30LX"),
                ("FIRM", "1.20.00(peopleflow fake)"), ("PROT", "SCIP 2.0"), ("SERI", "H0000000")))
            self._answer(conn, line, "00", body)
        elif cmd == "PP":
            self._answer(conn, line, "00", b"".join(scip.info_line(k, v) for k, v in self.params.info_lines()))
        elif cmd == "II":
            body = b"".join(scip.info_line(k, v) for k, v in (
                ("MODL", self.params.model), ("LASR", "ON" if self.laser_on else "OFF"),
                ("SCSP", f"Initial({self.params.scan_rpm}[rpm])"), ("MESM", "Measuring by Normal Mode"),
                ("SBPS", "Ethernet 100 [Mbps]"), ("TIME", f"{self.clock.now():06X}"),
                ("STAT", "Stable 000 no error.")))
            self._answer(conn, line, "00", body)
        elif cmd == "BM":
            self._answer(conn, line, "02" if self.laser_on else "00")
            self.laser_on = True
        elif cmd in ("QT", "RS", "RT"):
            self._stop_stream(conn)
            self.laser_on = False
            self._answer(conn, line, "00")
        elif cmd.startswith("TM"):
            arg = cmd[2:3]
            if arg == "1":
                self._answer(conn, line, "00", scip.line_with_sum(scip.encode_int(self.clock.now(), 4)))
            else:
                self._answer(conn, line, "00" if arg in ("0", "2") else "01")
        elif cmd[:2] in ("MD", "ME", "MS"):
            req = scip.parse_request(line)
            p = self.params
            if req is None:
                self._answer(conn, line, "02")
            elif not (p.amin <= req.start <= req.end <= p.amax):
                self._answer(conn, line, "04")
            else:
                self._answer(conn, line, "00")
                self._stop_stream(conn)
                self.laser_on = True
                conn.streaming = asyncio.ensure_future(self._stream(conn, req))
        else:
            self._answer(conn, line, "0E")

    def scan_values(self, req: scip.ScanRequest, stamp_ms: int) -> tuple[np.ndarray, np.ndarray | None]:
        p = self.params
        n = p.amax - p.amin + 1
        mm = self.scene.ranges_mm(stamp_ms / 1000.0, p.angle(p.amin), p.angle(1) - p.angle(0), n)
        mm[mm == 0] = 1  # no return: a UTM-30LX error code below DMIN
        mm = mm[req.start - p.amin : req.end - p.amin + 1]
        c = max(1, req.cluster)
        if c > 1:
            k = len(mm) // c
            mm = mm[: k * c].reshape(k, c).min(axis=1)
        mm = mm[: req.steps]
        limit = (1 << (6 * req.chars)) - 1
        mm = np.minimum(mm, limit)
        inten = np.where(mm > p.dmin, 4000 - np.minimum(mm // 10, 3000), 0) if req.intensity else None
        return mm, inten

    def corrupt(self, block: bytes) -> bytes:
        # Change one data character of the first data line; its checksum no longer matches.
        lines = block.split(b"\n")
        if len(lines) > 3 and len(lines[3]) > 10:
            ln = bytearray(lines[3])
            ln[5] = 0x30 + ((ln[5] - 0x30 + 1) & 0x3F)
            lines[3] = bytes(ln)
        return b"\n".join(lines)

    async def _stream(self, conn: Conn, req: scip.ScanRequest) -> None:
        ticker = Ticker(self.rate)
        remaining = req.remaining
        try:
            while not conn.closed:
                if not self.streaming_allowed.is_set():
                    await self.streaming_allowed.wait()
                    ticker.restart()
                if not conn.stalled:
                    stamp = self.clock.at(ticker.current)
                    mm, inten = self.scan_values(req, stamp)
                    if self.record:
                        self.sent[stamp] = (mm, inten)
                    left = max(0, remaining - 1) if req.remaining else 0
                    block = scip.encode_scan(req, left, stamp, mm, inten)
                    if not self.send_telegram(conn, block, self.corrupt, stamp):
                        return
                    await conn.drain()
                    if req.remaining:
                        remaining -= 1
                        if remaining <= 0:
                            return
                await ticker.wait()
        except asyncio.CancelledError:
            pass
