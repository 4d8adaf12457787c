"""Events service: tracks of each frame -> enter / exit / walk / stop events.

Subscribes to pf/<site>/tracks and the end markers; publishes each event on
pf/<site>/events/<event> (schemas/event.json: stamp_ns is when it happened, angle the
heading from the site frame's +x axis). All events are one flow-control stream
("events") with one seq counter. Exits of the tracks still alive at the end of a
finite input are published when tracking's end marker arrives (their last detection).
"""

from __future__ import annotations

from .. import graph, messages
from ..algorithms.events import EventParams
from ..algorithms.params import from_dict
from ..stages import EventsStage, TracksFrame, decode_tracks
from .base import OneInputStage, ServiceContext, await_consumers


async def main(ctx: ServiceContext) -> int:
    # the events table only: importing the whole pipeline (scipy) would cost every run its start-up time
    stage = EventsStage(ctx.site.portals, from_dict(EventParams, ctx.site.params("events")))
    pubs = {k: ctx.bus.publisher(ctx.keys.events(k), reliable=True, check=False) for k in ("enter", "exit", "walk", "stop")}
    gate = ctx.gate(graph.EVENTS)
    ctx.counters.update(events=0, bad=0)

    async def publish(events: list[dict]) -> None:
        for em in events:
            await gate.room(em["seq"])
            pubs[em["event"]].put_bytes(messages.encode(em, check=False))
        ctx.counters["events"] = stage.seq

    async def handle(msg: TracksFrame) -> None:
        events = stage.on_tracks(msg)
        if events:
            await publish(events)

    inputs = OneInputStage(ctx, ctx.keys.tracks, graph.TRACKS, "tracking")
    ctx.announce()
    await await_consumers(ctx, graph.EVENTS)
    if not await inputs.run(handle, decode_tracks):
        return 0
    await publish(stage.flush())
    ctx.end(graph.EVENTS, stage.seq - 1)
    ctx.set_state("draining")
    await gate.drained(stage.seq - 1)
    return 0
