"""What every service process shares: bus session, status heartbeat, counters,
clean stop on SIGINT / SIGTERM, and the --fast flow-control handshake.

A service is an `async def main(ctx: ServiceContext)`; `run_service` opens the
bus, announces the service once its subscribers are declared, publishes a
status message every second and a last one on the way out.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import messages
from ..bus import Bus, Publisher
from ..config import Site

STATUS_PERIOD_S = 1.0


@dataclass
class ServiceOptions:
    out_dir: Path | None = None
    fast: bool = False
    speed: float = 1.0
    duration: float | None = None
    flow_consumers: tuple[str, ...] = ()  # --fast: services whose acks gate a replayer
    extra: dict[str, Any] = field(default_factory=dict)


class ServiceContext:
    def __init__(self, site: Site, name: str, bus: Bus, options: ServiceOptions):
        self.site = site
        self.name = name
        self.bus = bus
        self.options = options
        self.keys = bus.keys
        self.counters: dict[str, Any] = {}
        self.stopping = asyncio.Event()
        self.state = "starting"
        self.message = ""
        self._status_pub: Publisher = bus.publisher(bus.keys.status(name))
        self._status_seq = 0
        self._flow_pub: Publisher | None = None
        self._flow_seq = 0

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def report(self, line: str) -> None:
        """One line for the user on stderr (bad input, reconnects, ...)."""
        print(line, file=sys.stderr, flush=True)

    def announce(self) -> None:
        """Declare the service alive: call once its subscribers exist."""
        self.bus.announce()
        self.set_state("running")

    def set_state(self, state: str, message: str = "") -> None:
        self.state, self.message = state, message
        self.publish_status()

    def publish_status(self) -> None:
        msg = messages.make(
            "status", self.name, self._status_seq, time.time_ns(),
            service=self.name, state=self.state, message=self.message,
            counters={k: v for k, v in self.counters.items() if isinstance(v, int | float | str | bool)},
        )
        self._status_seq += 1
        try:
            self._status_pub.put(msg)
        except Exception:  # status is best effort; never kill a service over it
            pass

    def ack(self, acked: dict[str, int]) -> None:
        """Flow control: tell replayers which scan seqs this service has fully processed."""
        if self._flow_pub is None:
            self._flow_pub = self.bus.publisher(self.keys.flow(self.name))
        self._flow_pub.put(messages.make("flow", self.name, self._flow_seq, time.time_ns(), service=self.name, acked=dict(acked)))
        self._flow_seq += 1


ServiceMain = Callable[[ServiceContext], Awaitable[int | None]]


async def _serve(site: Site, name: str, main: ServiceMain, options: ServiceOptions) -> int:
    loop = asyncio.get_running_loop()
    async with Bus(site, name) as bus:
        ctx = ServiceContext(site, name, bus, options)
        task = asyncio.current_task()

        def on_signal() -> None:
            # First signal: ask the service to finish cleanly. Second: cancel it.
            if ctx.stopping.is_set() and task is not None:
                task.cancel()
            ctx.stopping.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, on_signal)

        async def heartbeat() -> None:
            while True:
                await asyncio.sleep(STATUS_PERIOD_S)
                ctx.publish_status()

        hb = asyncio.create_task(heartbeat())
        rc = 1
        try:
            rc = int(await main(ctx) or 0)
            ctx.set_state("done")
        except asyncio.CancelledError:
            ctx.set_state("stopped")
            rc = 0
        except Exception as e:
            ctx.set_state("error", f"{type(e).__name__}: {e}")
            raise
        finally:
            hb.cancel()
        return rc


def run_service(site: Site, name: str, main: ServiceMain, options: ServiceOptions | None = None) -> int:
    return asyncio.run(_serve(site, name, main, options or ServiceOptions()))


async def until_stopped(ctx: ServiceContext, *aws: Awaitable[Any]) -> None:
    """Run the given coroutines until they finish or the service is asked to stop."""
    tasks = [asyncio.ensure_future(a) for a in aws]
    stopper = asyncio.ensure_future(ctx.stopping.wait())
    try:
        await asyncio.wait([*tasks, stopper], return_when=asyncio.FIRST_COMPLETED)
        for t in tasks:
            if t.done() and not t.cancelled() and t.exception() is not None:
                raise t.exception()
    finally:
        for t in [*tasks, stopper]:
            t.cancel()
        await asyncio.gather(*tasks, stopper, return_exceptions=True)
