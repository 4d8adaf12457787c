"""Events service: tracks of each frame -> enter / exit / walk / stop events.

Subscribes to pf/<site>/tracks and the end markers; publishes each event on
pf/<site>/events/<event> (schemas/event.json: stamp_ns is when it happened, angle the
heading from the site frame's +x axis). All events are one flow-control stream
("events") with one seq counter. Exits of the tracks still alive at the end of a
finite input are published when tracking's end marker arrives (their last detection).
"""

from __future__ import annotations

import asyncio
from types import SimpleNamespace
from typing import Any

from .. import graph, messages
from ..algorithms.events import Event, EventDetector
from ..algorithms.pipeline import Params
from .base import ServiceContext


def tracks_of(msg: dict[str, Any]) -> list[SimpleNamespace]:
    out = []
    stamp = int(msg["stamp_ns"])
    for t in msg.get("tracks", []):
        out.append(SimpleNamespace(
            id=int(t["id"]), x=float(t["x"]), y=float(t["y"]), heading=float(t["heading"]), state=str(t["state"]),
            first_ns=int(t.get("first_ns", stamp)), first_x=float(t.get("first_x", t["x"])),
            first_y=float(t.get("first_y", t["y"])), last_ns=int(t.get("last_ns", stamp)),
            last_x=float(t.get("last_x", t["x"])), last_y=float(t.get("last_y", t["y"])),
        ))
    return out


def event_message(seq: int, e: Event) -> dict[str, Any]:
    return messages.make("event", "events", seq, e.t_ns, track_id=e.track_id, event=e.event, x=float(e.x),
                         y=float(e.y), angle=float(e.angle), portal=e.portal, frame=int(e.frame))


async def main(ctx: ServiceContext) -> int:
    params = Params.from_site(ctx.site)
    det = EventDetector(ctx.site.portals, params.events)
    tracks_sub = ctx.bus.subscribe(ctx.keys.tracks)
    end_sub = ctx.bus.subscribe(ctx.keys.end("tracking"))
    pubs = {k: ctx.bus.publisher(ctx.keys.events(k), reliable=True, check=False) for k in ("enter", "exit", "walk", "stop")}
    gate = ctx.gate(graph.EVENTS)
    ctx.announce()
    # --fast: nothing may be published before the consumers listen (the flow gate counts on
    # their acks). Live, frames are processed from the first one: blocking here held the first
    # ~0.5 s of frames back (a start-up latency spike) while the consumers' liveliness was polled.
    consumers_up = ctx.bus.wait_for_services(graph.consumers(ctx.site, graph.EVENTS, ctx.options.graph), 60.0)
    if ctx.options.fast:
        missing = await consumers_up
        if missing:
            ctx.report(f"events: consumers not up after 60 s: {', '.join(sorted(missing))}; publishing anyway")
    else:
        waiter = asyncio.ensure_future(consumers_up)
        waiter.add_done_callback(lambda f: f.cancelled() or not f.result() or ctx.report(
            f"events: consumers not up after 60 s: {', '.join(sorted(f.result()))}"))
    seq = 0
    last_in = -1
    end_at: int | None = None
    done = asyncio.Event()
    ctx.counters.update(events=0, bad=0)

    async def publish(events: list[Event]) -> None:
        nonlocal seq
        for e in events:
            await gate.room(seq)
            pubs[e.event].put_bytes(messages.encode(event_message(seq, e), check=False))
            seq += 1
        ctx.counters["events"] = seq

    async def read_end() -> None:
        nonlocal end_at
        async for _key, msg in end_sub.messages():
            if msg.get("stream") == graph.TRACKS:
                end_at = int(msg["last_seq"])
                if last_in >= end_at:
                    done.set()

    async def read_tracks() -> None:
        nonlocal last_in
        async for batch in tracks_sub.batches():
            for key, payload in batch:
                try:
                    msg = messages.decode(payload, check=False)
                    events = det.frame(int(msg["stamp_ns"]), tracks_of(msg), [int(i) for i in msg.get("ended", [])],
                                       int(msg.get("frame", 0)))
                except (messages.MessageError, KeyError, TypeError, ValueError) as e:
                    ctx.count("bad")
                    ctx.report(f"events: bad tracks message on {key}: {e}")
                    continue
                await publish(events)
                last_in = int(msg["seq"])
                ctx.consumed(graph.TRACKS, last_in)
                if end_at is not None and last_in >= end_at:
                    done.set()

    ender = asyncio.ensure_future(read_end())
    reader = asyncio.ensure_future(read_tracks())
    stopper = asyncio.ensure_future(ctx.stopping.wait())
    finisher = asyncio.ensure_future(done.wait())
    try:
        await asyncio.wait([reader, stopper, finisher], return_when=asyncio.FIRST_COMPLETED)
        if reader.done() and reader.exception() is not None:
            raise reader.exception()
    finally:
        for t in (ender, reader, stopper, finisher):
            t.cancel()
    ctx.flush_acks()
    if not done.is_set():
        return 0
    await publish(det.flush())
    ctx.end(graph.EVENTS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
