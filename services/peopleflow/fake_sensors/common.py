"""What both fake sensors share: a synthetic scene, a device clock, fault injection,
and the TCP / pseudo-terminal plumbing.

Faults (`inject(kind)` or `--fault KIND@SECONDS`), applied to every open connection:
  disconnect  send the first half of the next telegram, then drop the connection
  garbage     send random bytes before the next telegram
  stall       stop sending on the open connections (they stay open, silent)
  checksum    send the next telegram with a wrong checksum
  truncate    send only the first half of the next telegram, then carry on
  powercycle  drop all connections, refuse new ones for a moment, restart the device
              clock and counters from zero
  kill        (command line only) send half a telegram and exit the process at once
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .. import clock

FAULTS = ("disconnect", "garbage", "stall", "checksum", "truncate", "powercycle", "kill")


def parse_fault(text: str) -> tuple[str, float]:
    """"garbage@2.5" -> ("garbage", 2.5)."""
    kind, sep, when = text.partition("@")
    if kind not in FAULTS or not sep:
        raise ValueError(f"fault {text!r}: expected KIND@SECONDS with KIND one of {', '.join(FAULTS)}")
    try:
        t = float(when)
    except ValueError:
        raise ValueError(f"fault {text!r}: {when!r} is not a number of seconds") from None
    return kind, t


class Scene:
    """A 12 x 8 m hall seen from its middle, with a few people walking across: millimetres per beam."""

    def __init__(self, people: int = 3, seed: int = 7, max_mm: int = 30000):
        rng = random.Random(seed)
        self.max_mm = max_mm
        self.people = [(rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(0.6, 1.4), rng.uniform(0, 2 * math.pi))
                       for _ in range(people)]
        self._cache: dict[tuple[float, float, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _walls(self, angle_min: float, inc: float, n: int):
        key = (angle_min, inc, n)
        if key not in self._cache:
            a = angle_min + inc * np.arange(n)
            c, s = np.cos(a), np.sin(a)
            with np.errstate(divide="ignore"):
                tx = np.where(c > 0, 7.0 / c, np.where(c < 0, -5.0 / c, np.inf))
                ty = np.where(s > 0, 4.0 / s, np.where(s < 0, -4.0 / s, np.inf))
            self._cache[key] = (np.minimum(tx, ty), c, s)
        return self._cache[key]

    def ranges_mm(self, t: float, angle_min: float, inc: float, n: int) -> np.ndarray:
        r, c, s = self._walls(angle_min, inc, n)
        r = r.copy()
        for x0, y0, speed, heading in self.people:
            # Walk back and forth along a line through (x0, y0).
            u = math.sin(t * speed / 3.0)
            px, py = x0 + 3.0 * u * math.cos(heading), y0 + 3.0 * u * math.sin(heading)
            b = px * c + py * s  # ray-circle (radius 0.25 m) intersection
            disc = b * b - (px * px + py * py - 0.0625)
            hit = (disc > 0) & (b > 0)
            r[hit] = np.minimum(r[hit], b[hit] - np.sqrt(disc[hit]))
        mm = np.round(r * 1000.0).astype(np.int64)
        mm[(mm > self.max_mm) | (mm < 0)] = 0
        return mm


class DeviceClock:
    """The fake device's counter: starts at `start` ticks, runs `1 + drift_ppm` fast, wraps."""

    def __init__(self, ticks_per_s: float, modulus: int, start: int = 0, drift_ppm: float = 0.0):
        self.tps = ticks_per_s
        self.modulus = modulus
        self.start = start
        self.rate = 1.0 + drift_ppm * 1e-6
        self.origin = time.monotonic()

    def reset(self, start: int = 0) -> None:
        self.start = start
        self.origin = time.monotonic()

    def now(self) -> int:
        return self.at(time.monotonic())

    def at(self, mono: float) -> int:
        """The counter at monotonic time `mono` (a scan's scheduled time, not when the loop got to it).

        It counts data time (clock.py): in a soak the counter runs as much faster as the host's
        data clock does, so the drift and the wrap-arounds of days pass in minutes.
        """
        elapsed = (mono - self.origin) * clock.SCALE
        return int(self.start + max(0.0, elapsed) * self.rate * self.tps) % self.modulus


@dataclass
class FakeStats:
    connections: int = 0
    scans_sent: int = 0  # complete, intact scans written
    damaged_sent: int = 0  # scans deliberately cut short or corrupted
    garbage_sent: int = 0  # bytes of garbage written
    faults: list[str] = field(default_factory=list)
    # Identity (device stamp / replay index) of the latest intact scans sent, and the latest
    # commands received: bounded, the fake may run for days.
    sent_ids: deque = field(default_factory=lambda: deque(maxlen=100_000))
    commands: deque = field(default_factory=lambda: deque(maxlen=10_000))


class Conn:
    """One client connection (TCP stream or pseudo-terminal)."""

    def __init__(self, writer=None, fd: int | None = None):
        self.writer = writer
        self.fd = fd
        self.closed = False
        self.faults: list[str] = []  # pending, consumed by the streaming loop
        self.stalled = False
        self.streaming: asyncio.Task | None = None

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        if self.writer is not None:
            self.writer.write(data)
        elif self.fd is not None:
            with contextlib.suppress(OSError):
                os.write(self.fd, data)

    async def drain(self) -> None:
        if self.writer is not None and not self.closed:
            try:
                await self.writer.drain()
            except (ConnectionError, OSError):
                self.close()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.streaming is not None:
            self.streaming.cancel()
        if self.writer is not None:
            with contextlib.suppress(Exception):
                self.writer.transport.abort()


class FakeServer:
    """Base of the fake sensors: listen, accept, hand bytes to `handle(conn, data)`, faults."""

    label = "fake"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, rate: float = 0.0, beams: int = 0,
                 kill_allowed: bool = False):
        self.host = host
        self.port = port
        self.rate = rate
        self.beams = beams
        self.kill_allowed = kill_allowed
        self.stats = FakeStats()
        self.conns: set[Conn] = set()
        self.scene = Scene()
        self._server: asyncio.base_events.Server | None = None
        self._refuse_until = 0.0
        self._pty_master: int | None = None
        self.t0 = time.monotonic()
        # Cleared: connections are served but no scan is streamed until it is set again.
        self.streaming_allowed = asyncio.Event()
        self.streaming_allowed.set()

    # -- lifecycle ---------------------------------------------------------------

    async def start(self) -> FakeServer:
        self._server = await asyncio.start_server(self._on_client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def stop(self) -> None:
        for c in list(self.conns):
            c.close()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None
        if self._pty_master is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._pty_master)
            with contextlib.suppress(OSError):
                os.close(self._pty_master)
            self._pty_master = None

    async def __aenter__(self) -> FakeServer:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def open_pty(self) -> str:
        """Serve one client on a pseudo-terminal (a stand-in for a serial / USB-ACM device);
        returns the device path to open."""
        import tty

        master, slave = os.openpty()
        tty.setraw(slave)
        path = os.ttyname(slave)
        self._pty_slave = slave  # kept open so the master never sees a hang-up between clients
        os.set_blocking(master, False)
        self._pty_master = master
        conn = Conn(fd=master)
        self.conns.add(conn)
        loop = asyncio.get_running_loop()

        def readable() -> None:
            try:
                data = os.read(master, 65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if data:
                self.handle(conn, data)

        loop.add_reader(master, readable)
        return path

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if time.monotonic() < self._refuse_until:
            writer.transport.abort()
            return
        conn = Conn(writer=writer)
        self.conns.add(conn)
        self.stats.connections += 1
        self.on_connect(conn)
        try:
            while not conn.closed:
                data = await reader.read(65536)
                if not data:
                    break
                self.handle(conn, data)
        except (ConnectionError, OSError):
            pass
        finally:
            conn.close()
            self.conns.discard(conn)

    # -- to implement ---------------------------------------------------------------

    def on_connect(self, conn: Conn) -> None:
        pass

    def handle(self, conn: Conn, data: bytes) -> None:
        raise NotImplementedError

    def power_cycle(self) -> None:
        """Restart the device clock and counters."""

    # -- faults ---------------------------------------------------------------------

    def inject(self, kind: str) -> None:
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}")
        self.stats.faults.append(kind)
        if kind == "powercycle":
            for c in list(self.conns):
                if c.fd is None:
                    c.close()
            self._refuse_until = time.monotonic() + 0.5
            self.power_cycle()
            return
        for c in self.conns:
            c.faults.append(kind)

    async def run_faults(self, schedule: list[tuple[str, float]]) -> None:
        """Inject each (kind, seconds after start) in time order."""
        for kind, when in sorted(schedule, key=lambda x: x[1]):
            await asyncio.sleep(max(0.0, self.t0 + when - time.monotonic()))
            self.inject(kind)

    def send_telegram(self, conn: Conn, good: bytes, corrupt, ident=None) -> bool:
        """Write one telegram, applying a pending fault. `corrupt(data)` returns a damaged copy.
        Returns False if the connection is gone after this."""
        if conn.stalled:
            return True
        fault = conn.faults.pop(0) if conn.faults else None
        if fault == "garbage":
            junk = bytes(random.getrandbits(8) for _ in range(random.randint(20, 200)))
            conn.write(junk)
            self.stats.garbage_sent += len(junk)
            fault = None
        if fault is None:
            conn.write(good)
            self.stats.scans_sent += 1
            self.stats.sent_ids.append(ident)
            return True
        if fault == "stall":
            conn.stalled = True
            return True
        if fault == "checksum":
            conn.write(corrupt(good))
            self.stats.damaged_sent += 1
            return True
        half = good[: max(1, len(good) // 2)]
        self.stats.damaged_sent += 1
        if fault == "kill" and self.kill_allowed:
            # Straight to the socket, bypassing asyncio's buffer, so the half telegram
            # really leaves before the process dies.
            sock = conn.writer.get_extra_info("socket") if conn.writer is not None else None
            with contextlib.suppress(OSError):
                if sock is not None:
                    os.write(sock.fileno(), half)
                elif conn.fd is not None:
                    os.write(conn.fd, half)
            os._exit(3)
        conn.write(half)
        if fault == "truncate":
            return True
        conn.close()  # disconnect (and kill when not allowed to exit)
        return False


class Ticker:
    """Fixed-rate schedule without drift: wait for tick k at t0 + k / rate."""

    def __init__(self, rate: float):
        self.period = 1.0 / rate
        self.next = time.monotonic()
        self.current = self.next  # scheduled time of the tick being served

    def restart(self) -> None:
        self.next = self.current = time.monotonic()

    async def wait(self) -> None:
        self.next += self.period
        self.current = self.next
        delay = self.next - time.monotonic()
        if delay < -1.0:  # fell far behind (suspended): restart the schedule
            self.restart()
            delay = 0.0
        await asyncio.sleep(max(0.0, delay))
