"""Events service: tracks of each frame -> enter / exit / walk / stop events.

Subscribes to pf/<site>/tracks and the end markers; publishes each event on
pf/<site>/events/<event> (schemas/event.json: stamp_ns is when it happened, angle the
heading from the site frame's +x axis). All events are one flow-control stream
("events") with one seq counter. Exits of the tracks still alive at the end of a
finite input are published when tracking's end marker arrives (their last detection).
"""

from __future__ import annotations

from typing import Any

import msgspec

from .. import graph, messages
from ..algorithms.events import Event, EventDetector, EventParams
from ..algorithms.params import from_dict
from .base import OneInputStage, ServiceContext, await_consumers


class TrackRow(msgspec.Struct):
    """What events need of one track of a `tracks` message (schemas/tracks.json); the
    first / last detection default to the frame's own position and time."""

    id: int
    x: float
    y: float
    heading: float
    state: str
    first_ns: int | None = None
    first_x: float | None = None
    first_y: float | None = None
    last_ns: int | None = None
    last_x: float | None = None
    last_y: float | None = None


class TracksFrame(msgspec.Struct):
    seq: int
    stamp_ns: int
    tracks: list[TrackRow]
    frame: int = 0
    ended: list[int] = []


# Decoded straight into the fields above (the rest of a tracks message is skipped unread):
# a third of the cost of a dict of every field and copying what is needed out of it.
_decode = messages.typed_decoder(TracksFrame)


def decode_tracks(payload: bytes) -> TracksFrame:
    msg = _decode(payload)
    for t in msg.tracks:
        if None in (t.first_ns, t.first_x, t.first_y, t.last_ns, t.last_x, t.last_y):
            # without its first / last detection a track stands for them itself, at this frame
            t.first_ns, t.last_ns = (msg.stamp_ns if v is None else v for v in (t.first_ns, t.last_ns))
            t.first_x, t.last_x = (t.x if v is None else v for v in (t.first_x, t.last_x))
            t.first_y, t.last_y = (t.y if v is None else v for v in (t.first_y, t.last_y))
    return msg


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

    async def handle(msg: TracksFrame) -> None:
        events = det.frame(msg.stamp_ns, msg.tracks, msg.ended, msg.frame)
        if events:
            await publish(events)

    stage = OneInputStage(ctx, ctx.keys.tracks, graph.TRACKS, "tracking")
    ctx.announce()
    await await_consumers(ctx, graph.EVENTS)
    if not await stage.run(handle, decode_tracks):
        return 0
    await publish(det.flush())
    ctx.end(graph.EVENTS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
