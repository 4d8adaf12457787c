"""A fake SICK LMS1xx on TCP: CoLa-A or CoLa-B, synthetic or replayed scans, fault injection.

It answers the commands a client sends (SetAccessMode, DeviceIdent, FirmwareVersion,
SCdevicestate, mLMPsetscancfg, LMDscandatacfg, LMCstartmeas, Run, LMCstopmeas,
LMDscandata subscribe / unsubscribe) and, once subscribed, streams LMDscandata at
`rate`. With a replayed capture (Wireshark JSON export) it answers with the recorded
replies where it has them and serves the recorded scan telegrams byte for byte
(CoLa-B; re-encoded for CoLa-A).
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
from pathlib import Path

import numpy as np

from ..drivers import sick_cola as cola
from .common import Conn, DeviceClock, FakeServer, Ticker

CLIENT_METHODS = ("sMN", "sRN", "sWN", "sEN")
REPLY = {"sMN": "sAN", "sRN": "sRA", "sWN": "sWA", "sEN": "sEA"}


def load_capture(path: str | Path) -> tuple[dict[tuple[str, str], bytes], list[bytes]]:
    """Sensor replies by (method, name) and the scan telegram payloads, from a Wireshark JSON
    export whose packets hold `_source.layers.tcp["tcp.payload"]` as colon-separated hex."""
    packets = json.loads(Path(path).read_text(encoding="utf-8"))
    streams = {"client": cola.ColaBFramer(), "sensor": cola.ColaBFramer()}
    direction = "sensor"
    for i, pkt in enumerate(packets):
        try:
            hexes = pkt["_source"]["layers"]["tcp"]["tcp.payload"]
        except (KeyError, TypeError):
            continue
        try:
            data = bytes.fromhex(hexes.replace(":", ""))
        except ValueError:
            raise ValueError(f"{path}: packet {i + 1}: tcp.payload is not hex") from None
        if data.startswith(cola.COLA_B_MAGIC) and len(data) >= 11:
            direction = "client" if data[8:11].decode("latin-1") in CLIENT_METHODS else "sensor"
        streams[direction].feed(data)
    replies: dict[tuple[str, str], bytes] = {}
    scans: list[bytes] = []
    for payload in streams["sensor"].frames():
        if cola.is_scandata(payload):
            scans.append(payload)
        else:
            method, name, _ = cola.split_head(payload)
            replies.setdefault((method, name), payload)
    return replies, scans


class FakeSick(FakeServer):
    label = "sick"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, protocol: str = "cola-b", rate: float = 50.0,
                 beams: int = 541, replay: str | Path | None = None, loop_replay: bool = True,
                 intensities: bool = False, start_us: int = 0, drift_ppm: float = 0.0,
                 kill_allowed: bool = False):
        super().__init__(host, port, rate, beams, kill_allowed)
        if protocol not in ("cola-a", "cola-b"):
            raise ValueError(f"unknown protocol {protocol!r}")
        self.binary = protocol == "cola-b"
        self.intensities = intensities
        self.clock = DeviceClock(1e6, 1 << 32, start_us, drift_ppm)
        self.scan_counter = 0
        self.telegram_counter = 0
        self.replies: dict[tuple[str, str], bytes] = {}
        self.replay: list[bytes] = []
        self.replay_index = 0
        self.loop_replay = loop_replay
        if replay is not None:
            self.replies, scans = load_capture(replay)
            # Serve CoLa-B bytes exactly as recorded; CoLa-A gets the same telegram re-encoded.
            self.replay = scans if self.binary else [
                cola.encode_scandata(cola.decode_scandata(p, True), False) for p in scans]
            if not self.binary:
                self.replies = {}

    @property
    def replay_done(self) -> bool:
        return bool(self.replay) and not self.loop_replay and self.replay_index >= len(self.replay)

    def power_cycle(self) -> None:
        self.clock.reset(0)
        self.scan_counter = self.telegram_counter = 0

    def on_connect(self, conn: Conn) -> None:
        conn.framer = cola.make_framer(self.binary)

    # -- commands -------------------------------------------------------------------

    def handle(self, conn: Conn, data: bytes) -> None:
        framer = conn.framer
        framer.feed(data)
        for payload in framer.frames():
            self._command(conn, payload)

    def _reply(self, conn: Conn, method: str, name: str, args=()) -> None:
        recorded = self.replies.get((method, name))
        if recorded is not None and not args:
            conn.write(cola.frame(recorded, self.binary))
        else:
            conn.write(cola.command(method, name, args, self.binary))

    def _args(self, rest, fmt: str) -> list[int] | None:
        try:
            if self.binary:
                return list(struct.unpack_from(">" + fmt, rest))
            return [cola.parse_int(t) for t in rest.decode("latin-1").split()[: len(fmt)]]
        except (struct.error, cola.ColaError):
            return None

    def _command(self, conn: Conn, payload: bytes) -> None:
        method, name, rest = cola.split_head(payload)
        self.stats.commands.append(f"{method} {name}")
        key = (method, name)
        if key == ("sMN", "SetAccessMode"):
            a = self._args(rest, "BI")
            ok = a is not None and a[0] in (2, 3, 4) and a[1] in (cola.LOGIN_PASSWORD, 0xB21ACE26, 0x81BE23AA)
            conn.write(cola.command("sAN", name, [("B", 1 if ok else 0)], self.binary))
        elif key == ("sRN", "DeviceIdent"):
            self._reply(conn, "sRA", name, [("s", "LMS1xx peopleflow fake"), ("s", "V1.0")])
        elif key == ("sRN", "FirmwareVersion"):
            self._reply(conn, "sRA", name, [("s", "V1.80")] if (("sRA", name) not in self.replies) else ())
        elif key == ("sRN", "SCdevicestate"):
            self._reply(conn, "sRA", name, [("B", 1)] if (("sRA", name) not in self.replies) else ())
        elif key == ("sMN", "mLMPsetscancfg"):
            a = self._args(rest, "IhIii")
            if a is None or a[0] <= 0 or a[2] <= 0 or a[4] <= a[3]:
                conn.write(cola.command("sAN", name, [("B", 3)], self.binary))
                return
            self.rate = a[0] / 100.0
            self.beams = (a[4] - a[3]) // a[2] + 1
            conn.write(cola.command("sAN", name, [("B", 0), ("I", a[0]), ("h", a[1]), ("I", a[2]),
                                                  ("i", a[3]), ("i", a[4])], self.binary))
        elif key == ("sWN", "LMDscandatacfg"):
            a = self._args(rest, "BBB")
            if a is not None:
                self.intensities = bool(a[2])
            conn.write(cola.command("sWA", name, (), self.binary))
        elif key in (("sMN", "LMCstartmeas"), ("sMN", "LMCstopmeas")):
            conn.write(cola.command("sAN", name, [("B", 0)], self.binary))
        elif key == ("sMN", "Run"):
            conn.write(cola.command("sAN", name, [("B", 1)], self.binary))
        elif key == ("sEN", "LMDscandata"):
            a = self._args(rest, "B")
            on = bool(a and a[0])
            conn.write(cola.command("sEA", name, [("B", 1 if on else 0)], self.binary))
            if on and (conn.streaming is None or conn.streaming.done()):
                conn.streaming = asyncio.ensure_future(self._stream(conn))
            elif not on and conn.streaming is not None:
                conn.streaming.cancel()
                conn.streaming = None
        elif key == ("sRN", "LMDscandata"):
            conn.write(cola.frame(self.next_payload(method="sRA"), self.binary))
        elif (REPLY.get(method), name) in self.replies:
            self._reply(conn, REPLY[method], name)  # recorded answer to a command we do not model
        else:
            # Unknown command: CoLa error 2 ("method or variable unknown").
            conn.write(cola.frame(b"sFA " + (b"\x00\x02" if self.binary else b"2"), self.binary))

    # -- scans ------------------------------------------------------------------------

    def next_payload(self, method: str = "sSN", when: float | None = None) -> bytes | None:
        if self.replay:
            if self.replay_index >= len(self.replay):
                if not self.loop_replay:
                    return None
                self.replay_index = 0
            p = self.replay[self.replay_index]
            self.replay_index += 1
            return p
        return cola.encode_scandata(self.synthetic(when), self.binary, method)

    def synthetic(self, when: float | None = None) -> cola.ScanTelegram:
        """A scan taken at monotonic time `when` (default now), sent 3 ms later."""
        n = max(2, int(self.beams))
        step = round(2_700_000 / (n - 1))
        start = -450_000
        now_us = self.clock.now() if when is None else self.clock.at(when + 0.003)
        self.last_stamp_us = (now_us - 3000) & 0xFFFFFFFF
        mm = self.scene.ranges_mm(now_us / 1e6, math.radians(start / 1e4 - 90), math.radians(step / 1e4), n)
        mm = np.clip(mm, 0, 65535).astype(np.uint16)
        self.scan_counter = (self.scan_counter + 1) & 0xFFFF
        self.telegram_counter = (self.telegram_counter + 1) & 0xFFFF
        t = cola.ScanTelegram(
            serial_number=0x0114097A, telegram_counter=self.telegram_counter, scan_counter=self.scan_counter,
            time_since_startup_us=(now_us - 3000) & 0xFFFFFFFF, time_of_transmission_us=now_us,
            scan_frequency=round(self.rate * 100), measurement_frequency=round(self.rate * n * 4 / 3 / 100),
            channels16=[cola.Channel("DIST1", 1.0, 0.0, start, step, mm)],
        )
        if self.intensities:
            rssi = np.where(mm > 0, 200 - np.minimum(mm // 100, 150), 0).astype(np.uint8)
            t.channels8.append(cola.Channel("RSSI1", 1.0, 0.0, start, step, rssi, 8))
        return t

    def corrupt(self, telegram: bytes) -> bytes:
        bad = bytearray(telegram)
        if self.binary:
            bad[-1] ^= 0x5A  # wrong XOR checksum
        else:
            # CoLa-A has no checksum: a value token that is not hex makes it undecodable.
            i = bad.find(b" DIST1 ")
            j = bad.find(b" ", i + 40) if i >= 0 else -1
            if j > 0:
                bad[j + 1 : j + 2] = b"Z"
        return bytes(bad)

    async def _stream(self, conn: Conn) -> None:
        ticker = Ticker(self.rate if self.rate > 0 else 50.0)
        try:
            while not conn.closed:
                if not self.streaming_allowed.is_set():
                    await self.streaming_allowed.wait()
                    ticker.restart()
                payload = None if conn.stalled else self.next_payload(when=ticker.current)
                if payload is not None:
                    ident = self.replay_index - 1 if self.replay else self.last_stamp_us
                    if not self.send_telegram(conn, cola.frame(payload, self.binary), self.corrupt, ident):
                        return
                    await conn.drain()
                await ticker.wait()
        except asyncio.CancelledError:
            pass
