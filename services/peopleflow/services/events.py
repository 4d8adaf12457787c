"""Events service: tracks of each frame -> enter / exit / walk / stop events.

Subscribes to pf/<site>/tracks and the end markers; publishes each event on
pf/<site>/events/<event> (schemas/event.json: stamp_ns is when it happened, angle the
heading from the site frame's +x axis). All events are one flow-control stream
("events") with one seq counter. Exits of the tracks still alive at the end of a
finite input are published when tracking's end marker arrives (their last detection).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from .. import graph, messages
from ..algorithms.events import Event, EventDetector, EventParams
from ..algorithms.params import from_dict
from .base import OneInputStage, ServiceContext, await_consumers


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
    # the events table only: importing the whole pipeline (scipy) would cost every run its start-up time
    det = EventDetector(ctx.site.portals, from_dict(EventParams, ctx.site.params("events")))
    pubs = {k: ctx.bus.publisher(ctx.keys.events(k), reliable=True, check=False) for k in ("enter", "exit", "walk", "stop")}
    gate = ctx.gate(graph.EVENTS)
    seq = 0
    ctx.counters.update(events=0, bad=0)

    async def publish(events: list[Event]) -> None:
        nonlocal seq
        for e in events:
            await gate.room(seq)
            pubs[e.event].put_bytes(messages.encode(event_message(seq, e), check=False))
            seq += 1
        ctx.counters["events"] = seq

    async def handle(msg: dict[str, Any]) -> None:
        events = det.frame(int(msg["stamp_ns"]), tracks_of(msg), [int(i) for i in msg.get("ended", [])],
                           int(msg.get("frame", 0)))
        await publish(events)

    stage = OneInputStage(ctx, ctx.keys.tracks, graph.TRACKS, "tracking")
    ctx.announce()
    await await_consumers(ctx, graph.EVENTS)
    if not await stage.run(handle):
        return 0
    await publish(det.flush())
    ctx.end(graph.EVENTS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
