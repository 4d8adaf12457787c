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
a tracks subscription). Live: a frame goes out
as soon as its reference scan is processed, with the other sensors' latest scans moved
by the tracked people's motion (algorithms/fusion.py; [fusion] max_wait_ms > 0 makes it
wait that long for slower sensors instead); a silent sensor is never waited for.
"""

from __future__ import annotations

import asyncio
import gc
import time
from typing import Any

import numpy as np

from .. import graph, messages
from ..algorithms.detectors import Detection, make_detector
from ..algorithms.foreground import ScanMismatch
from ..algorithms.fusion import FusedFrame, Fuser, SensorPoints, inverse_pose
from ..algorithms.people import warm_up
from ..algorithms.pipeline import Params, SensorCal, SensorStage, people_of_frames
from .base import ServiceContext, await_consumers

TICK_S = 0.01  # live: how often held frames are re-checked against the max wait
CLUSTER_BATCH = 64  # frames clustered in one mean shift call (--fast; beyond this, no gain: bench)
TRACKS_FRESH_NS = 300_000_000  # tracks older than this are not used for motion compensation


def load_calibration(ctx: ServiceContext) -> tuple[dict[str, SensorCal], dict[str, Any]]:
    """Calibration and saved background models, when the site has them."""
    site = ctx.site
    cal: dict[str, SensorCal] = {}
    backgrounds: dict[str, Any] = {}
    path = site.calibration_file
    if path is None or not path.exists():
        return cal, backgrounds
    from ..io.calibration_file import CalibrationFileError, load_backgrounds, read_calibration

    try:
        c = read_calibration(path)
        for sid, s in c.sensors.items():
            cal[sid] = SensorCal(s.x, s.y, s.yaw, s.time_offset_ms)
    except CalibrationFileError as e:
        ctx.report(f"fusion: {e}; using the site file's poses")
    backgrounds.update(load_backgrounds(path, [s.id for s in site.sensors], lambda line: ctx.report(
        f"fusion: {line}; learning that sensor's background from its first scans")))
    return cal, backgrounds


def make_stages(ctx: ServiceContext, params: Params) -> dict[str, SensorStage]:
    cal, backgrounds = load_calibration(ctx)
    stages = {}
    for s in ctx.site.sensors:
        c = cal.get(s.id)
        if c is None:
            c = SensorCal(s.pose.x, s.pose.y, s.pose.yaw, 0.0) if s.pose else SensorCal()
            if s.pose is None:
                ctx.report(f"fusion: sensor {s.id!r} has no pose in the site file and no calibration; placed at the origin")
        det = make_detector(s.detector, params.fusion_table, backgrounds.get(s.id), s.range_max)
        stages[s.id] = SensorStage(s.id, det, c, s.mobile)
    return stages


def detections_message(seq: int, fr: FusedFrame, people: list, ref_pose: tuple[float, float, float] | None) -> dict:
    dets = []
    for p in people:
        # legs: (x, y) tuples of floats, written as msgpack arrays like lists
        d: dict[str, Any] = {"x": p.x, "y": p.y, "score": p.score, "legs": p.legs, "sensors": sorted(p.sensors)}
        if ref_pose is not None:
            sx, sy = inverse_pose(np.array([[p.x, p.y]]), *ref_pose)[0]
            d["sx"], d["sy"] = float(sx), float(sy)
        dets.append(d)
    fields: dict[str, Any] = dict(frame=fr.frame, scan_seqs=dict(fr.scan_seqs), detections=dets,
                                  points=messages.points_bytes(fr.points))
    if fr.free:
        fields["free"] = [dict(sensor=f.sensor, x=f.x, y=f.y, yaw=f.yaw, angle_min=f.angle_min,
                               angle_increment=f.angle_increment, bins=len(f.ranges)) for f in fr.free]
        fields["free_ranges"] = messages.f32_bytes(np.concatenate([f.ranges for f in fr.free]))
    if ref_pose is not None:
        fields["ref_pose"] = [float(v) for v in ref_pose]
    return messages.make("detections", "fusion", seq, fr.t_ns, **fields)


def process_scans(stage: SensorStage, msgs: list[dict], ctx: ServiceContext) -> list[tuple[SensorPoints, Detection, dict]]:
    """One sensor's scan messages, in order: runs of one geometry go through the detector as
    one stack (a replay's scans all share one); a bad scan is reported and left out."""
    out: list[tuple[SensorPoints, Detection, dict]] = []
    run: list[tuple[dict, np.ndarray]] = []

    def bad(msg: dict, e: Exception) -> None:
        ctx.count("bad")
        ctx.report(f"fusion: {stage.id} scan {msg.get('seq')}: {e}")

    def flush() -> None:
        if not run:
            return
        first = run[0][0]
        try:
            done = stage.process_many([int(m["stamp_ns"]) for m, _ in run], np.stack([r for _, r in run]),
                                      float(first["angle_min"]), float(first["angle_increment"]), [int(m["seq"]) for m, _ in run])
            out.extend((sp, det, m) for (sp, det), (m, _) in zip(done, run, strict=True))
        except ScanMismatch:
            # Only a scan that does not fit the sensor is bad input; any other exception
            # is a bug and ends the service (the supervisor restarts it) with nothing half done.
            for m, r in run:  # find the bad one(s): scan by scan
                try:
                    sp, det = stage.process(int(m["stamp_ns"]), r, float(m["angle_min"]), float(m["angle_increment"]), int(m["seq"]))
                    out.append((sp, det, m))
                except ScanMismatch as e:
                    bad(m, e)
        run.clear()

    geometry = None
    for msg in msgs:
        try:
            ranges = messages.f32_array(msg["ranges"])
            g = (float(msg["angle_min"]), float(msg["angle_increment"]), len(ranges))
            int(msg["stamp_ns"]), int(msg["seq"])
        except (KeyError, TypeError, ValueError) as e:
            bad(msg, e)
            continue
        if g != geometry:
            flush()
            geometry = g
        run.append((msg, ranges))
    flush()
    return out


async def main(ctx: ServiceContext) -> int:
    site = ctx.site
    params = Params.from_site(site)
    warm_up()  # the clustering kernels, loaded now rather than in the first frame
    gc.freeze()  # numba's objects (~10^5) live as long as the process: out of the collector's sight
    stages = make_stages(ctx, params)
    ref = site.reference.id
    fuser = Fuser(ref, list(stages), params.fusion)
    fast = ctx.options.fast
    queue: asyncio.Queue = asyncio.Queue()

    subs = []
    for s in site.sensors:
        subs.append(("scan", s.id, ctx.bus.subscribe(ctx.keys.scan(s.id))))
        if s.mobile:
            subs.append(("odom", s.id, ctx.bus.subscribe(ctx.keys.odom(s.id))))
    subs.append(("calibration", "", ctx.bus.subscribe(ctx.keys.calibration)))
    subs.append(("end", "", ctx.bus.subscribe(ctx.keys.end("*"))))
    if not fast:
        # live only: under --fast the tracker runs frames behind, its tracks never fresh
        # enough to move another sensor's points to a frame's time (TRACKS_FRESH_NS)
        subs.append(("tracks", "", ctx.bus.subscribe(ctx.keys.tracks)))
    fg_pub = {s.id: ctx.bus.publisher(ctx.keys.foreground(s.id), reliable=fast, check=False, batch=fast)
              for s in site.sensors}
    det_pub = ctx.bus.publisher(ctx.keys.detections, reliable=True, check=False, batch=fast)
    gate = ctx.gate(graph.DETECTIONS)

    async def pump(what: str, sensor: str, sub) -> None:
        async for batch in sub.batches():
            await queue.put((what, sensor, batch))

    pumps = [asyncio.ensure_future(pump(w, s, sub)) for w, s, sub in subs]
    ctx.announce()
    await await_consumers(ctx, graph.DETECTIONS)

    seq = 0
    fg_seq = {s.id: 0 for s in site.sensors}
    fuser_end_pending: dict[str, int] = {}  # sensors whose end marker overtook their last scans
    motion: tuple[int, np.ndarray, np.ndarray] | None = None  # stamp, positions, velocities
    last_scan_seq: dict[str, int] = {}
    last_odom_seq: dict[str, int] = {}
    ctx.counters.update(frames=0, scans=0, bad=0, late=0)

    async def emit(frames: list[FusedFrame]) -> None:
        nonlocal seq
        for at in range(0, len(frames), CLUSTER_BATCH):
            chunk = frames[at:at + CLUSTER_BATCH]
            for fr, people in zip(chunk, people_of_frames(chunk, params.clustering), strict=True):
                st = stages[ref]
                ref_pose = st.pose_at(fr.t_ns) if st.mobile else None
                await gate.room(seq)
                det_pub.put_bytes(messages.encode(detections_message(seq, fr, people, ref_pose), check=False))
                seq += 1
                for sid, a in fr.acks.items():
                    ctx.consumed(graph.scan_stream(sid), a)
        ctx.counters["frames"] = seq

    def motion_for_poll() -> tuple[np.ndarray, np.ndarray] | None:
        if motion is None or not fuser.pending:
            return None
        if abs(fuser.pending[0].t_ns - motion[0]) > TRACKS_FRESH_NS:
            return None
        return motion[1], motion[2]

    def wall() -> float | None:
        return None if fast else time.monotonic()

    async def ticker() -> None:
        while True:
            await asyncio.sleep(TICK_S)
            await queue.put(("tick", "", []))

    tick_task = None if fast else asyncio.ensure_future(ticker())
    stop_task = asyncio.ensure_future(ctx.stopping.wait())
    try:
        while True:
            get = asyncio.ensure_future(queue.get())
            done, _ = await asyncio.wait([get, stop_task], return_when=asyncio.FIRST_COMPLETED)
            if get not in done:
                get.cancel()
                break
            what, sensor, batch = get.result()
            decoded = []
            for _key, payload in batch:
                try:
                    decoded.append(messages.decode(payload, check=False))
                except messages.MessageError as e:
                    ctx.count("bad")
                    ctx.report(f"fusion: bad message on {_key}: {e}")
            if what == "scan":
                for sp, det, msg in process_scans(stages[sensor], decoded, ctx):
                    fg = messages.make(
                        "foreground", "fusion", fg_seq[sensor], int(msg["stamp_ns"]), sensor=sensor,
                        scan_seq=int(msg["seq"]), detector=stages[sensor].detector.name,
                        points=messages.points_bytes(det.points), beams=messages.i32_bytes(det.beams),
                        scores=messages.f32_bytes(det.scores),
                    )
                    fg_seq[sensor] += 1
                    fg_pub[sensor].put_bytes(messages.encode(fg, check=False))
                    fuser.add(sp, wall())
                    last_scan_seq[sensor] = int(msg["seq"])
                    ctx.count("scans")
            else:
                for msg in decoded:
                    if what == "odom":
                        st = stages[sensor]
                        if st.odom is not None:
                            st.odom.add(st.t_ref(int(msg["stamp_ns"])), float(msg["x"]), float(msg["y"]), float(msg["yaw"]))
                        last_odom_seq[sensor] = int(msg["seq"])
                        ctx.consumed(graph.odom_stream(sensor), int(msg["seq"]))
                    elif what == "calibration" and msg.get("kind") == "calibration":
                        for sid, c in msg.get("sensors", {}).items():
                            if sid in stages:
                                stages[sid].cal = SensorCal(float(c["x"]), float(c["y"]), float(c["yaw"]),
                                                            float(c.get("time_offset_ms", 0.0)))
                    elif what == "tracks" and msg.get("kind") == "tracks":
                        trs = msg.get("tracks", [])
                        motion = (int(msg["stamp_ns"]), np.array([[t["x"], t["y"]] for t in trs]).reshape(-1, 2),
                                  np.array([[t["vx"], t["vy"]] for t in trs]).reshape(-1, 2))
                    elif what == "end" and msg.get("kind") == "end":
                        src, stream = msg.get("source"), msg.get("stream", "")
                        if src in stages and stream == graph.scan_stream(src):
                            if int(msg.get("last_seq", -1)) > last_scan_seq.get(src, -1):
                                # the end overtook scans still in flight: note it, end once they are in
                                fuser_end_pending[src] = int(msg["last_seq"])
                            else:
                                fuser.end(src)
            for src, last in list(fuser_end_pending.items()):
                if last_scan_seq.get(src, -1) >= last:
                    fuser.end(src)
                    del fuser_end_pending[src]
            await emit(fuser.poll(wall(), motion_for_poll()))
            ctx.counters["late"] = fuser.dropped_late
            if fuser.all_ended and not fuser_end_pending:
                break
    finally:
        for t in pumps:
            t.cancel()
        if tick_task is not None:
            tick_task.cancel()
        stop_task.cancel()
    # end of input (or stop): what is still held goes out, then the end marker
    await emit(fuser.poll(flush=True))
    for sid, last in last_scan_seq.items():
        ctx.consumed(graph.scan_stream(sid), last)
    ctx.flush_acks()
    if ctx.stopping.is_set() and not fuser.all_ended:
        return 0
    ctx.end(graph.DETECTIONS, seq - 1)
    ctx.set_state("draining")
    await gate.drained(seq - 1)
    return 0

