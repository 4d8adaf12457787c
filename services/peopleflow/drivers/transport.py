"""Byte transports for the drivers: TCP (asyncio streams) and serial (pyserial on a thread).

Both give the same small interface: `await read()` returns the next chunk of bytes
with the host time it arrived (b"" at end of stream), `await write(data)`, `close()`.
The receive time is taken as soon as the bytes are handed over, because it feeds
the clock estimator; it is the monotonic clock (clock.monotonic_ns: time.monotonic_ns outside soaks), which no step of
the wall clock moves (the driver service maps it onto the wall clock).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from pathlib import Path

from .. import clock


class TransportError(ConnectionError):
    """Cannot connect, or the connection broke."""


class Transport:
    name = "transport"

    async def read(self) -> tuple[bytes, int]:
        raise NotImplementedError

    async def write(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError


class TcpTransport(Transport):
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, name: str):
        self._reader = reader
        self._writer = writer
        self.name = name

    @classmethod
    async def connect(cls, host: str, port: int, timeout: float = 3.0) -> TcpTransport:
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout)
        except (TimeoutError, OSError) as e:
            raise TransportError(f"tcp://{host}:{port}: {e or 'connect timed out'}") from None
        sock = writer.get_extra_info("socket")
        if sock is not None:
            import socket

            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return cls(reader, writer, f"tcp://{host}:{port}")

    async def read(self) -> tuple[bytes, int]:
        try:
            data = await self._reader.read(65536)
        except OSError as e:
            raise TransportError(f"{self.name}: {e}") from None
        return data, clock.monotonic_ns()

    async def write(self, data: bytes) -> None:
        try:
            self._writer.write(data)
            await asyncio.wait_for(self._writer.drain(), 3.0)
        except (TimeoutError, OSError) as e:
            raise TransportError(f"{self.name}: write failed: {e or 'timed out'}") from None

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            self._writer.close()
            await asyncio.wait_for(self._writer.wait_closed(), 1.0)


class SerialTransport(Transport):
    """pyserial in a reader thread that hands chunks to the loop; writes go through a thread too."""

    def __init__(self, port, name: str, loop: asyncio.AbstractEventLoop):
        self._port = port
        self.name = name
        self._loop = loop
        self._queue: asyncio.Queue[tuple[bytes, int] | BaseException] = asyncio.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._reader, name=f"serial-{name}", daemon=True)
        self._thread.start()

    @classmethod
    async def connect(cls, path: str | Path, baudrate: int = 115200, timeout: float = 3.0) -> SerialTransport:
        import serial

        def open_port():
            return serial.Serial(str(path), baudrate=baudrate, timeout=0.05, write_timeout=2.0)

        try:
            port = await asyncio.wait_for(asyncio.to_thread(open_port), timeout)
        except (TimeoutError, OSError, ValueError, serial.SerialException) as e:
            raise TransportError(f"serial://{path}: {e or 'open timed out'}") from None
        return cls(port, f"serial://{path}", asyncio.get_running_loop())

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                n = self._port.in_waiting
                data = self._port.read(max(1, n))
            except Exception as e:  # device unplugged: SerialException / OSError
                self._put(e)
                return
            if data:
                self._put((data, clock.monotonic_ns()))

    def _put(self, item) -> None:
        with contextlib.suppress(RuntimeError):  # loop closed
            self._loop.call_soon_threadsafe(self._queue.put_nowait, item)

    async def read(self) -> tuple[bytes, int]:
        item = await self._queue.get()
        if isinstance(item, BaseException):
            raise TransportError(f"{self.name}: {item}")
        return item

    async def write(self, data: bytes) -> None:
        try:
            await asyncio.to_thread(self._port.write, data)
        except Exception as e:
            raise TransportError(f"{self.name}: write failed: {e}") from None

    async def close(self) -> None:
        self._stop.set()
        await asyncio.to_thread(self._thread.join, 1.0)
        with contextlib.suppress(Exception):
            self._port.close()


def connector(kind: str, host: str | None = None, port: int | None = None, path: str | Path | None = None,
              baudrate: int = 115200, timeout: float = 3.0):
    """A zero-argument coroutine factory that opens a fresh transport (used on every reconnect)."""
    if kind == "tcp":
        if host is None or port is None:
            raise ValueError("tcp transport needs host and port")
        return lambda: TcpTransport.connect(host, port, timeout)
    if kind == "serial":
        if path is None:
            raise ValueError("serial transport needs a device path")
        return lambda: SerialTransport.connect(path, baudrate, timeout)
    raise ValueError(f"no transport for source kind {kind!r}")
