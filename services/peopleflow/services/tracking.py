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

from .. import graph, messages
from ..algorithms import fusion
from ..algorithms.pipeline import Params
from ..algorithms.tracker import warm_up
from ..stages import DetectionsFrame, TrackingStage, decode_detections
from .base import OneInputStage, ServiceContext, await_consumers


async def main(ctx: ServiceContext) -> int:
    # the kernels, loaded now rather than in a frame: the tracker's and the clustering's,
    # then the visibility test's
    warm_up()
    fusion.warm_up()
    stage = TrackingStage(Params.from_site(ctx.site))
    gc.freeze()  # numba's and scipy's objects (~10^5) live as long as the process: out of the collector's sight
    pub = ctx.bus.publisher(ctx.keys.tracks, reliable=True, check=False, batch=ctx.options.fast)
    gate = ctx.gate(graph.TRACKS)
    ctx.counters.update(frames=0, tracks=0, bad=0)

    async def handle(msg: DetectionsFrame) -> None:
        tm = stage.on_detections(msg)
        await gate.room(tm["seq"])
        pub.put_bytes(messages.encode(tm, check=False))
        ctx.counters.update(frames=stage.seq, tracks=stage.tracks_now)

    inputs = OneInputStage(ctx, ctx.keys.detections, graph.DETECTIONS, "fusion")
    ctx.announce()
    await await_consumers(ctx, graph.TRACKS)
    if not await inputs.run(handle, decode_detections):
        return 0
    ctx.end(graph.TRACKS, stage.seq - 1)
    ctx.set_state("draining")
    await gate.drained(stage.seq - 1)
    return 0
