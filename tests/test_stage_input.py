"""A stage's input on the real bus (services/base.py OneInputStage): bad input is acknowledged
so a --fast run still ends, and live input is bounded (the oldest dropped and counted)."""

from __future__ import annotations

import asyncio
import time

import pytest

from busutil import free_port, memory_site
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.services.base import OneInputStage, ServiceContext, ServiceOptions
from peopleflow.services.events import decode_tracks

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def bus_env(monkeypatch):
    monkeypatch.setenv("PEOPLEFLOW_BUS", f"tcp/127.0.0.1:{free_port()}")


def _tracks(seq: int) -> dict:
    return messages.make("tracks", "tracking", seq, seq + 1, frame=seq, tracks=[])


NOT_MSGPACK = b"\xc1 not msgpack"  # 0xc1 is never used in msgpack: no seq can be read
NO_TRACKS = messages.encode(messages.make("tracks", "tracking", 2, 3, frame=2), check=False)  # seq 2, no tracks


@pytest.mark.parametrize("last", [NO_TRACKS, NOT_MSGPACK], ids=["seq-readable", "not-msgpack"])
async def test_a_bad_last_message_still_ends_a_fast_stage(bus_env, last):
    """--fast: the end marker names seq 2, which does not decode. The stage must acknowledge
    it (its producer drains on that ack) and finish, not wait for it forever."""
    site = memory_site()
    async with Bus(site, "stage", listen=True) as bus:
        ctx = ServiceContext(site, "stage", bus, ServiceOptions(fast=True))
        stage = OneInputStage(ctx, bus.keys.tracks, "tracks", "tracking")
        pub = bus.publisher(bus.keys.tracks)
        end_pub = bus.publisher(bus.keys.end("tracking"))
        handled: list[int] = []

        async def handle(msg) -> None:
            handled.append(msg.seq)

        async def feed() -> None:
            await asyncio.sleep(0.3)
            for seq in range(2):
                pub.put(_tracks(seq))
            pub.put_bytes(last)
            end_pub.put(messages.make("end", "tracking", 0, time.time_ns(), stream="tracks", last_seq=2))

        feeder = asyncio.ensure_future(feed())
        assert await asyncio.wait_for(stage.run(handle, decode_tracks), 5.0) is True
        await feeder
    assert handled == [0, 1]
    assert ctx.counters.get("bad") == 1
    assert ctx._acked["tracks"] == 2, "the bad message is acknowledged as the seq it stands for"


async def _flood(fast: bool, n: int = 600) -> tuple[OneInputStage, ServiceContext, list[int]]:
    """n tracks messages reach a stage that is busy elsewhere; then it runs (live: until it
    has caught up; --fast: until the end marker)."""
    site = memory_site()
    async with Bus(site, "stage", listen=True) as bus:
        ctx = ServiceContext(site, "stage", bus, ServiceOptions(fast=fast))
        stage = OneInputStage(ctx, bus.keys.tracks, "tracks", "tracking")
        pub = bus.publisher(bus.keys.tracks)
        await asyncio.sleep(0.3)
        for seq in range(n):
            pub.put(_tracks(seq))
        deadline = time.monotonic() + 20
        while stage.sub.samples < n and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        assert stage.sub.samples == n
        ctx.publish_status()
        handled: list[int] = []

        async def handle(msg) -> None:
            handled.append(msg.seq)
            if msg.seq == n - 1:
                ctx.stopping.set()

        if fast:
            bus.publisher(bus.keys.end("tracking")).put(
                messages.make("end", "tracking", 0, time.time_ns(), stream="tracks", last_seq=n - 1))
        await asyncio.wait_for(stage.run(handle, decode_tracks), 10.0)
    return stage, ctx, handled


async def test_live_input_is_bounded_and_drops_the_oldest(bus_env):
    stage, ctx, handled = await _flood(fast=False)
    dropped = stage.sub.dropped
    assert 0 < dropped < 600, "live: a stage that falls behind holds a bounded backlog"
    assert ctx.counters.get("dropped") == dropped, "the drops are in the service status"
    assert handled == list(range(dropped, 600)), "the oldest went, the rest in order"


async def test_fast_input_is_never_dropped(bus_env):
    stage, ctx, handled = await _flood(fast=True)
    assert stage.sub.dropped == 0 and "dropped" not in ctx.counters
    assert handled == list(range(600))
