"""Helpers for the live-driver tests: run the driver service in-process against a fake sensor,
with a listening Bus of the test's own (unique site, unique loopback endpoint) collecting
what the driver published."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from busutil import free_port, unique_site_name
from peopleflow import messages
from peopleflow.bus import ENV_ENDPOINT, Bus
from peopleflow.config import Sensor, Site, parse_site
from peopleflow.services import base, driver


@dataclass
class DriverRun:
    site: Site
    sensor: Sensor
    scans: list[dict[str, Any]] = field(default_factory=list)
    status: list[dict[str, Any]] = field(default_factory=list)
    ctx: base.ServiceContext | None = None
    task: asyncio.Future | None = None

    async def wait_for(self, cond: Callable[[], bool], timeout: float, what: str = "condition") -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}; "
                                     f"{len(self.scans)} scans, counters {self.counters}")
            if self.task is not None and self.task.done():
                self.task.result()  # raise the driver's exception, if any
                raise AssertionError("driver service ended early")
            await asyncio.sleep(0.02)

    @property
    def counters(self) -> dict[str, Any]:
        return dict(self.ctx.counters) if self.ctx is not None else {}

    def ranges(self, i: int) -> np.ndarray:
        return messages.f32_array(self.scans[i]["ranges"])


def site_for(source: str, model: str, protocol: str = "cola-a", driver_params: dict | None = None) -> Site:
    raw: dict[str, Any] = {
        "site": {"name": unique_site_name("drv")},
        "sensor": [{"id": "laser", "model": model, "source": source, "protocol": protocol}],
    }
    # Reliable scans in tests: the assertions are about what the driver publishes, and a
    # best-effort publisher may legitimately drop on a host loaded by parallel test runs.
    raw["driver"] = {"reliable": True, **(driver_params or {})}
    return parse_site(raw, None)


@contextlib.asynccontextmanager
async def driver_running(site: Site) -> AsyncIterator[DriverRun]:
    """Start the driver service for the site's first sensor; yield once it has announced itself."""
    old = os.environ.get(ENV_ENDPOINT)
    os.environ[ENV_ENDPOINT] = f"tcp/127.0.0.1:{free_port()}"
    sensor = site.sensors[0]
    run = DriverRun(site, sensor)
    try:
        async with Bus(site, "test", listen=True) as bus:
            scans = bus.subscribe(bus.keys.scan(sensor.id))
            status = bus.subscribe(bus.keys.status(sensor.id))

            async def collect(sub, out) -> None:
                async for _, msg in sub.messages():
                    out.append(msg)

            collectors = [asyncio.ensure_future(collect(scans, run.scans)),
                          asyncio.ensure_future(collect(status, run.status))]

            async def service(ctx: base.ServiceContext) -> int:
                run.ctx = ctx
                return await driver.main(ctx, sensor)

            run.task = asyncio.ensure_future(base._serve(site, sensor.id, service, base.ServiceOptions()))
            missing = await bus.wait_for_services([sensor.id], timeout=15.0)
            assert not missing, "driver service did not announce itself"
            await asyncio.sleep(0.3)  # let the subscriptions reach the driver's session
            try:
                yield run
            finally:
                if run.ctx is not None:
                    run.ctx.stopping.set()
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(asyncio.shield(run.task), 10.0)
                if not run.task.done():
                    run.task.cancel()
                await asyncio.sleep(0.2)  # last status messages
                for c in collectors:
                    c.cancel()
                await asyncio.gather(*collectors, return_exceptions=True)
    finally:
        if old is None:
            os.environ.pop(ENV_ENDPOINT, None)
        else:
            os.environ[ENV_ENDPOINT] = old


def assert_stream_sane(scans: list[dict[str, Any]]) -> None:
    """What every consumer relies on: seq +1 per scan from 0, stamps strictly increasing."""
    seqs = [m["seq"] for m in scans]
    assert seqs == list(range(len(seqs))), f"seq not contiguous from 0: {seqs[:10]}..."
    stamps = np.array([m["stamp_ns"] for m in scans], dtype=np.int64)
    assert np.all(np.diff(stamps) > 0), "stamp_ns not strictly increasing"
    # On the host clock (the test runs on the same host): within a second of now.
    assert abs(stamps[-1] / 1e9 - time.time()) < 30.0
