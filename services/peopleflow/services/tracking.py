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

from typing import Any

import numpy as np

from .. import graph, messages
from ..algorithms.fusion import FreeSpace, inverse_pose, visible
from ..algorithms.people import Person, warm_up
from ..algorithms.pipeline import Params
from ..algorithms.tracker import Tracker, TrackOut
from .base import OneInputStage, ServiceContext, await_consumers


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
    d: dict[str, Any] = {
        "id": tr.id, "x": tr.x, "y": tr.y, "vx": tr.vx, "vy": tr.vy, "heading": tr.heading, "state": tr.state,
        "age": tr.age, "hits": tr.hits, "coasting": tr.coasting, "legs": [[float(a), float(b)] for a, b in tr.legs],
        "first_ns": tr.first_ns, "first_x": tr.first_x, "first_y": tr.first_y,
        "last_ns": tr.last_ns, "last_x": tr.last_x, "last_y": tr.last_y,
    }
    if ref_pose is not None:
        sx, sy = inverse_pose(np.array([[tr.x, tr.y]]), *ref_pose)[0]
        d["sx"], d["sy"] = float(sx), float(sy)
    return d


def step(tracker: Tracker, msg: dict[str, Any]) -> tuple[list[TrackOut], list[TrackOut]]:
    if msg.get("free") and "free_ranges" in msg:
        def vis(xy: np.ndarray) -> np.ndarray:  # the free space is unpacked only when asked
            return visible(free_of(msg), xy)
    else:
        vis = None
    return tracker.step(int(msg["stamp_ns"]), people_of(msg), vis)


async def main(ctx: ServiceContext) -> int:
    params = Params.from_site(ctx.site)
    warm_up()  # the clustering kernels, loaded now rather than in a frame
    tracker = Tracker(params.tracking, params.clustering)
    pub = ctx.bus.publisher(ctx.keys.tracks, reliable=True, check=False, batch=ctx.options.fast)
    gate = ctx.gate(graph.TRACKS)
    seq = 0
    ctx.counters.update(frames=0, tracks=0, bad=0)

    async def handle(msg: dict[str, Any]) -> None:
        nonlocal seq
        out, ended = step(tracker, msg)
        ref_pose = msg.get("ref_pose")
        tm = messages.make(
            "tracks", "tracking", seq, int(msg["stamp_ns"]), frame=int(msg.get("frame", seq)),
            scan_seqs=msg.get("scan_seqs", {}), tracks=[track_dict(t, ref_pose) for t in out],
            ended=[int(t.id) for t in ended],
        )
        await gate.room(seq)
        pub.put_bytes(messages.encode(tm, check=False))
        seq += 1
        ctx.counters.update(frames=seq, tracks=len(out))

    stage = OneInputStage(ctx, ctx.keys.detections, graph.DETECTIONS, "fusion")
    ctx.announce()
    await await_consumers(ctx, graph.TRACKS)
    if not await stage.run(handle):
        return 0
    ctx.end(graph.TRACKS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0
