"""Tracking service: detections of each fused frame -> confirmed tracks of that frame.

Subscribes to pf/<site>/detections and the end markers; publishes one `tracks`
message per detections message (stamp = the frame's reference-clock time), with the
ids of tracks deleted in that frame in `ended`. x, y are site-frame positions; for a
mobile reference sensor `sx, sy` give them in that sensor's own frame at the frame
time (from the frame's `ref_pose`). The free space fusion sends with each frame lets
the tracker tell occluded people (keep coasting) from people who have gone.

--fast (flow.md): each detections message is acknowledged once its tracks message is
out; after fusion's end marker (and every detection up to its last_seq) the service
publishes end(tracks), waits until events and the recorder have drained it, and exits.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from .. import graph, messages
from ..algorithms.fusion import FreeSpace, inverse_pose, visible
from ..algorithms.people import Person
from ..algorithms.pipeline import Params
from ..algorithms.tracker import Tracker, TrackOut
from .base import ServiceContext


def people_of(msg: dict[str, Any]) -> list[Person]:
    out = []
    for d in msg.get("detections", []):
        legs = [(float(a), float(b)) for a, b in d.get("legs", [])]
        out.append(Person(float(d["x"]), float(d["y"]), float(d["score"]), legs, frozenset(d.get("sensors", []))))
    return out


def free_of(msg: dict[str, Any]) -> list[FreeSpace]:
    free = msg.get("free") or []
    if not free or "free_ranges" not in msg:
        return []
    r = messages.f32_array(msg["free_ranges"])
    out, k = [], 0
    for f in free:
        n = int(f["bins"])
        if k + n > len(r):
            break
        out.append(FreeSpace(float(f["x"]), float(f["y"]), float(f["yaw"]), float(f["angle_min"]),
                             float(f["angle_increment"]), r[k:k + n], str(f.get("sensor", ""))))
        k += n
    return out


def track_dict(tr: TrackOut, ref_pose: list[float] | None) -> dict[str, Any]:
    d: dict[str, Any] = dict(
        id=tr.id, x=tr.x, y=tr.y, vx=tr.vx, vy=tr.vy, heading=tr.heading, state=tr.state, age=tr.age,
        hits=tr.hits, coasting=tr.coasting, legs=[[float(a), float(b)] for a, b in tr.legs],
        first_ns=tr.first_ns, first_x=tr.first_x, first_y=tr.first_y,
        last_ns=tr.last_ns, last_x=tr.last_x, last_y=tr.last_y,
    )
    if ref_pose is not None:
        sx, sy = inverse_pose(np.array([[tr.x, tr.y]]), *ref_pose)[0]
        d["sx"], d["sy"] = float(sx), float(sy)
    return d


def step(tracker: Tracker, msg: dict[str, Any]) -> tuple[list[TrackOut], list[TrackOut]]:
    free = free_of(msg)
    vis = (lambda xy: visible(free, xy)) if free else None
    return tracker.step(int(msg["stamp_ns"]), people_of(msg), vis)


async def main(ctx: ServiceContext) -> int:
    params = Params.from_site(ctx.site)
    tracker = Tracker(params.tracking, params.clustering)
    det_sub = ctx.bus.subscribe(ctx.keys.detections)
    end_sub = ctx.bus.subscribe(ctx.keys.end("fusion"))
    pub = ctx.bus.publisher(ctx.keys.tracks, reliable=True, check=False)
    gate = ctx.gate(graph.TRACKS)
    ctx.announce()
    # --fast: nothing may be published before the consumers listen (the flow gate counts on
    # their acks). Live, frames are processed from the first one: blocking here held the first
    # ~0.5 s of frames back (a start-up latency spike) while the consumers' liveliness was polled.
    consumers_up = ctx.bus.wait_for_services(graph.consumers(ctx.site, graph.TRACKS, ctx.options.graph), 60.0)
    if ctx.options.fast:
        missing = await consumers_up
        if missing:
            ctx.report(f"tracking: consumers not up after 60 s: {', '.join(sorted(missing))}; publishing anyway")
    else:
        waiter = asyncio.ensure_future(consumers_up)
        waiter.add_done_callback(lambda f: f.cancelled() or not f.result() or ctx.report(
            f"tracking: consumers not up after 60 s: {', '.join(sorted(f.result()))}"))
    seq = 0
    last_in = -1
    end_at: int | None = None
    done = asyncio.Event()
    ctx.counters.update(frames=0, tracks=0, bad=0)

    async def read_end() -> None:
        nonlocal end_at
        async for _key, msg in end_sub.messages():
            if msg.get("stream") == graph.DETECTIONS:
                end_at = int(msg["last_seq"])
                if last_in >= end_at:
                    done.set()

    async def read_detections() -> None:
        nonlocal seq, last_in
        async for batch in det_sub.batches():
            for key, payload in batch:
                try:
                    msg = messages.decode(payload, check=False)
                    out, ended = step(tracker, msg)
                except (messages.MessageError, KeyError, TypeError, ValueError) as e:
                    ctx.count("bad")
                    ctx.report(f"tracking: bad detections message on {key}: {e}")
                    continue
                ref_pose = msg.get("ref_pose")
                tm = messages.make(
                    "tracks", "tracking", seq, int(msg["stamp_ns"]), frame=int(msg.get("frame", seq)),
                    scan_seqs=msg.get("scan_seqs", {}), tracks=[track_dict(t, ref_pose) for t in out],
                    ended=[int(t.id) for t in ended],
                )
                await gate.room(seq)
                pub.put_bytes(messages.encode(tm, check=False))
                seq += 1
                last_in = int(msg["seq"])
                ctx.consumed(graph.DETECTIONS, last_in)
                ctx.counters.update(frames=seq, tracks=len(out))
                if end_at is not None and last_in >= end_at:
                    done.set()

    ender = asyncio.ensure_future(read_end())
    reader = asyncio.ensure_future(read_detections())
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
    ctx.end(graph.TRACKS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
