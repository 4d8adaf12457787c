"""Fusion service: every sensor's scans -> foreground per sensor -> fused people detections.

Subscribes to each sensor's scan (and odom) key, to the calibration key (time-sync
service) and to the end markers; publishes a `foreground` message per scan
(pf/<site>/sensor/<id>/foreground) and a `detections` message per fused frame (one per
reference scan, stamped with it on the reference clock) with the people found by the
two mean-shift levels. At start it loads the site's calibration file when it exists
(else poses from the site file, offsets 0) and the background models `peopleflow
calibrate` saved beside it; a fixed sensor without a saved model learns one from its
first scans.

--fast (flow.md): scans are acknowledged once the frames that needed them are out
(a frame at t needs every live sensor's data past t: Fuser watermarks); after every
sensor's end marker the held frames are flushed, `end(detections)` is published and
the service exits when tracking and the recorder have drained it. Frames are clustered
a batch at a time (one mean shift call for up to CLUSTER_BATCH frames, each as if
alone) and a batch of one sensor's scans goes through its detector as one stack. The
tracker runs frames behind under --fast, so there is no motion compensation there (nor
a tracks subscription). Live: a frame goes out once its reference scan is processed and
each other sensor's scan nearest to it in time is in (algorithms/fusion.py: a wait of at
most half that sensor's period plus transport, bounded by [fusion] max_wait_ms; 0 takes
the latest scans at once); a silent sensor is never waited for. Live with [fusion]
compensate = true, the other sensors' points are moved by the tracked people's motion.
"""

from __future__ import annotations

import asyncio
import gc
import time

from .. import graph, messages
from ..algorithms.people import warm_up
from ..algorithms.pipeline import Params
from ..io.calibration_file import site_calibration
from ..stages import FusionStage, sensor_stages
from .base import ServiceContext, await_consumers

TICK_S = 0.01  # live: how often held frames are re-checked against the max wait


class FusionService:
    """The bus side of the fusion stage: one queue of everything that arrives, decoded
    and handed to the stage; what the stage makes is published and acknowledged."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        site = ctx.site
        params = Params.from_site(site)
        self.fast = ctx.options.fast
        calibration, backgrounds = site_calibration(site, lambda line: ctx.report(f"fusion: {line}"))
        self.stage = FusionStage(site.reference.id, params, sensor_stages(site, params, calibration, backgrounds),
                                 live=not self.fast, report=ctx.report)
        # Live, a pump waits while fusion is busy and its bounded subscription drops the
        # oldest (ServiceContext.subscribe_input): fusion catches up with fresh scans instead
        # of lagging ever more. Calibration and end markers are never dropped.
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=0 if self.fast else 1)
        bus, keys = ctx.bus, ctx.keys
        self.subs = []
        for s in site.sensors:
            self.subs.append(("scan", s.id, ctx.subscribe_input(keys.scan(s.id))))
            if s.mobile:
                self.subs.append(("odom", s.id, ctx.subscribe_input(keys.odom(s.id))))
        self.subs.append(("calibration", "", bus.subscribe(keys.calibration)))
        self.subs.append(("end", "", bus.subscribe(keys.end("*"))))
        if not self.fast and params.fusion.compensate:
            # live only: under --fast the tracker runs frames behind, its tracks never fresh
            # enough to move another sensor's points to a frame's time (stages.TRACKS_FRESH_NS)
            self.subs.append(("tracks", "", ctx.subscribe_input(keys.tracks)))
        self.fg_pub = {s.id: bus.publisher(keys.foreground(s.id), reliable=self.fast, check=False, batch=self.fast)
                       for s in site.sensors}
        self.det_pub = bus.publisher(keys.detections, reliable=True, check=False, batch=self.fast)
        self.gate = ctx.gate(graph.DETECTIONS)
        self.last_scan_seq: dict[str, int] = {}
        self.calibration_problem = ""
        self.bad_messages = 0  # payloads that did not decode (the stage counts the scans that do not fit)
        ctx.counters.update(frames=0, scans=0, bad=0, late=0)

    def wall(self) -> float | None:
        return None if self.fast else time.monotonic()

    async def run(self) -> int:
        ctx = self.ctx

        async def pump(what: str, sensor: str, sub) -> None:
            async for batch in sub.batches():
                await self.queue.put((what, sensor, batch))

        async def ticker() -> None:
            while True:
                await asyncio.sleep(TICK_S)
                await self.queue.put(("tick", "", []))

        pumps = [asyncio.ensure_future(pump(w, s, sub)) for w, s, sub in self.subs]
        ctx.announce()
        await await_consumers(ctx, graph.DETECTIONS)
        tick_task = None if self.fast else asyncio.ensure_future(ticker())
        stop_task = asyncio.ensure_future(ctx.stopping.wait())
        try:
            while not self.stage.done:
                get = asyncio.ensure_future(self.queue.get())
                done, _ = await asyncio.wait([get, stop_task], return_when=asyncio.FIRST_COMPLETED)
                if get not in done:
                    get.cancel()
                    break
                await self.handle(*get.result())
        finally:
            for t in pumps:
                t.cancel()
            if tick_task is not None:
                tick_task.cancel()
            stop_task.cancel()
        # end of input (or stop): what is still held goes out, then the end marker
        await self.emit(flush=True)
        for sid, last in self.last_scan_seq.items():
            ctx.consumed(graph.scan_stream(sid), last)
        ctx.flush_acks()
        if ctx.stopping.is_set() and not self.stage.done:
            return 0
        ctx.end(graph.DETECTIONS, self.stage.seq - 1)
        ctx.set_state("draining")
        await self.gate.drained(self.stage.seq - 1)
        return 0

    async def handle(self, what: str, sensor: str, batch: list[tuple[str, bytes]]) -> None:
        ctx, stage, wall = self.ctx, self.stage, self.wall()
        decoded = []
        for key, payload in batch:
            try:
                decoded.append(messages.decode(payload, check=False))
            except messages.MessageError as e:
                self.bad_messages += 1
                ctx.report(f"fusion: bad message on {key}: {e}")
        if what == "scan":
            self.publish_foreground(stage.on_scans(sensor, decoded, wall))
            if decoded:
                self.last_scan_seq[sensor] = int(decoded[-1]["seq"])
        elif what == "tick":
            self.publish_foreground(stage.tick(wall))
        for msg in decoded if what != "scan" else ():
            kind = msg.get("kind")
            if what == "odom":
                self.publish_foreground(stage.on_odom(sensor, msg, wall))
                ctx.consumed(graph.odom_stream(sensor), int(msg["seq"]))
            elif what == "calibration" and kind == "calibration":
                try:
                    stage.on_calibration(msg)
                except messages.MessageError as e:
                    self.bad_messages += 1
                    if str(e) != self.calibration_problem:  # time-sync repeats it every second
                        self.calibration_problem = str(e)
                        ctx.report(f"fusion: bad calibration message, the last good one kept: {e}")
            elif what == "tracks" and kind == "tracks":
                stage.on_tracks(msg)
            elif what == "end" and kind == "end":
                self.publish_foreground(stage.on_end(msg, wall))
        await self.emit()
        ctx.counters.update(scans=stage.scans, bad=stage.bad + self.bad_messages, late=stage.dropped_late)

    def publish_foreground(self, fgs: list[dict]) -> None:
        for fg in fgs:
            self.fg_pub[fg["sensor"]].put_bytes(messages.encode(fg, check=False))

    async def emit(self, flush: bool = False) -> None:
        ctx = self.ctx
        for fr in self.stage.frames(self.wall(), flush=flush):
            await self.gate.room(fr.message["seq"])
            self.det_pub.put_bytes(messages.encode(fr.message, check=False))
            for sid, a in fr.acks.items():
                ctx.consumed(graph.scan_stream(sid), a)
        ctx.counters["frames"] = self.stage.seq


async def main(ctx: ServiceContext) -> int:
    warm_up()  # the clustering kernels, loaded now rather than in the first frame
    gc.freeze()  # numba's objects (~10^5) live as long as the process: out of the collector's sight
    return await FusionService(ctx).run()
