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

import gc
from typing import Any

import msgspec
import numpy as np

from .. import graph, messages
from ..algorithms import fusion
from ..algorithms.fusion import FreeSpace, inverse_pose, visible
from ..algorithms.pipeline import Params
from ..algorithms.tracker import Tracker, TrackOut, warm_up
from .base import OneInputStage, ServiceContext, await_consumers


class DetectionRow(msgspec.Struct):
    """One detection of a `detections` message (schemas/detections.json), decoded with the
    fields the tracker reads of a people.Person (`prior` is the tracker's, not the wire's)."""

    x: float
    y: float
    score: float
    legs: list[tuple[float, float]] = []
    prior: int = -1


class FreeRow(msgspec.Struct):
    x: float
    y: float
    yaw: float
    angle_min: float
    angle_increment: float
    bins: int
    sensor: str = ""


class DetectionsFrame(msgspec.Struct):
    seq: int
    stamp_ns: int
    detections: list[DetectionRow]
    frame: int | None = None
    scan_seqs: dict[str, int] = {}
    free: list[FreeRow] = []
    free_ranges: bytes | None = None
    ref_pose: list[float] | None = None


# Decoded straight into the fields above, the fused points and the rest skipped unread:
# cheaper than a dict of every field and the Person objects made from it.
decode_detections = messages.typed_decoder(DetectionsFrame)


def free_of(msg: DetectionsFrame) -> list[FreeSpace]:
    if not msg.free or msg.free_ranges is None:
        return []
    r = messages.f32_array(msg.free_ranges)
    out, k = [], 0
    for f in msg.free:
        n = f.bins
        if k + n > len(r):
            break
        out.append(FreeSpace(f.x, f.y, f.yaw, f.angle_min, f.angle_increment, r[k:k + n], f.sensor))
        k += n
    return out


def track_dict(tr: TrackOut, ref_pose: list[float] | None) -> dict[str, Any]:
    d: dict[str, Any] = {
        "id": tr.id, "x": tr.x, "y": tr.y, "vx": tr.vx, "vy": tr.vy, "heading": tr.heading, "state": tr.state,
        # legs: (x, y) tuples of floats, written as msgpack arrays like lists
        "age": tr.age, "hits": tr.hits, "coasting": tr.coasting, "legs": tr.legs,
        "first_ns": tr.first_ns, "first_x": tr.first_x, "first_y": tr.first_y,
        "last_ns": tr.last_ns, "last_x": tr.last_x, "last_y": tr.last_y,
    }
    if ref_pose is not None:
        sx, sy = inverse_pose(np.array([[tr.x, tr.y]]), *ref_pose)[0]
        d["sx"], d["sy"] = float(sx), float(sy)
    return d


def step(tracker: Tracker, msg: DetectionsFrame) -> tuple[list[TrackOut], list[TrackOut]]:
    if msg.free and msg.free_ranges is not None:
        def vis(xy: np.ndarray) -> np.ndarray:  # the free space is unpacked only when asked
            return visible(free_of(msg), xy)
    else:
        vis = None
    return tracker.step(msg.stamp_ns, msg.detections, vis)


async def main(ctx: ServiceContext) -> int:
    params = Params.from_site(ctx.site)
    # the kernels, loaded now rather than in a frame: the tracker's and the clustering's,
    # then the visibility test's
    warm_up()
    fusion.warm_up()
    tracker = Tracker(params.tracking, params.clustering)
    gc.freeze()  # numba's and scipy's objects (~10^5) live as long as the process: out of the collector's sight
    pub = ctx.bus.publisher(ctx.keys.tracks, reliable=True, check=False, batch=ctx.options.fast)
    gate = ctx.gate(graph.TRACKS)
    seq = 0
    ctx.counters.update(frames=0, tracks=0, bad=0)

    async def handle(msg: DetectionsFrame) -> None:
        nonlocal seq
        out, ended = step(tracker, msg)
        ref_pose = msg.ref_pose
        tm = messages.make(
            "tracks", "tracking", seq, msg.stamp_ns, frame=seq if msg.frame is None else msg.frame,
            scan_seqs=msg.scan_seqs, tracks=[track_dict(t, ref_pose) for t in out],
            ended=[int(t.id) for t in ended],
        )
        await gate.room(seq)
        pub.put_bytes(messages.encode(tm, check=False))
        seq += 1
        ctx.counters.update(frames=seq, tracks=len(out))

    stage = OneInputStage(ctx, ctx.keys.detections, graph.DETECTIONS, "fusion")
    ctx.announce()
    await await_consumers(ctx, graph.TRACKS)
    if not await stage.run(handle, decode_detections):
        return 0
    ctx.end(graph.TRACKS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
