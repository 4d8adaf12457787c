"""Time-sync service: publishes the site's calibration and keeps the clock offsets live.

At start it loads the site's calibration file (`[calibration] file`, written by
`peopleflow calibrate`); without one, the site file's poses with zero offsets. Right after
announcing itself, and then every `[timesync] period_s` (1 s), it publishes a
`calibration` message on pf/<site>/calibration:
`sensors = {id: {x, y, yaw, time_offset_ms, drift_ppm?, icp_rmse_m?}}`. The background
models saved beside the calibration file are published too (`background` messages on
pf/<site>/sensor/<id>/background), at start and every `background_every_s` (10 s).

Live refinement (clock drift during long captures; `[timesync] refine`, default on when a
sensor is live, off for replays of recorded logs that calibrate already aligned): the
service subscribes to the fixed sensors' scans, keeps the last `window_s` (60 s) of each
sensor's foreground (against the saved background models, else models learnt from the
first `learn_scans` scans), and every `every_s` (20 s of data) re-runs the fine levels of
the temporal correlation around the current offset (+- `max_step_ms`). An accepted
estimate (correlation >= `min_score`) moves the offset (smoothed by `gain`), a drift in
ppm is fitted over the accepted estimates, and the corrected calibration is published at
once (and in every later message). The refinement itself is algorithms/offset_tracking.py;
it runs in a thread, one at a time, on a snapshot of the data (LiveRefinement).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import messages
from ..algorithms import background as bg
from ..algorithms import offset_tracking
from ..algorithms.offset_tracking import OffsetTracker, RefineJob, RefineParams
from ..algorithms.params import from_dict
from .base import ServiceContext


@dataclass
class TimesyncParams(RefineParams):
    """[timesync]: the service's own settings and the refinement's (RefineParams)."""

    period_s: float = 1.0
    refine: bool | None = None  # None: on when any sensor is live
    background_every_s: float = 10.0


def initial_calibration(ctx: ServiceContext) -> tuple[str, dict[str, dict[str, float]], str]:
    """(reference, sensors, where from): the calibration file, else the site file's poses."""
    site = ctx.site
    sensors: dict[str, dict[str, float]] = {}
    where = "site file"
    path = site.calibration_file
    if path is not None and path.exists():
        from ..io.calibration_file import CalibrationFileError, read_calibration

        try:
            cal = read_calibration(path)
            for sid, s in cal.sensors.items():
                d = {"x": s.x, "y": s.y, "yaw": s.yaw, "time_offset_ms": s.time_offset_ms}
                for k in ("drift_ppm", "icp_rmse_m"):
                    v = s.extra.get(k)
                    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                        d[k] = float(v)
                sensors[sid] = d
            where = str(path)
        except CalibrationFileError as e:
            ctx.report(f"timesync: {e}; using the site file's poses")
    for s in site.sensors:
        if s.id not in sensors and s.pose is not None:
            sensors[s.id] = {"x": s.pose.x, "y": s.pose.y, "yaw": s.pose.yaw, "time_offset_ms": 0.0}
    return site.reference.id, sensors, where


class LiveRefinement:
    """The trackers' refinements, run off the event loop one at a time.

    `add` and `poll` are called on the loop, by every sensor's listener. A refinement works
    on the snapshot `OffsetTracker.take` makes there, so the scans that keep coming while it
    runs in its thread change nothing it reads (iterating the trackers' deques from the
    thread failed with "deque mutated during iteration", and took the listener down).
    A refinement that fails is reported (one line; `refine_errors` in the status) and the
    trackers keep being refined as usual.
    """

    def __init__(self, trackers: dict[str, OffsetTracker], report: Callable[[str], None],
                 count: Callable[[str], None], accepted: Callable[[str, OffsetTracker, float], None]):
        self.trackers = trackers
        self._report, self._count, self._accepted = report, count, accepted
        self._task: asyncio.Future | None = None

    def add(self, sid: str, stamp_ns: int, angle_min: float, angle_increment: float, ranges: np.ndarray) -> None:
        for tr in self.trackers.values():
            tr.add(sid, stamp_ns, angle_min, angle_increment, ranges)

    def poll(self) -> None:
        """Start the refinement of a tracker that is due, unless one is running."""
        if self.busy:
            return
        for tid, tr in self.trackers.items():
            if tr.ready():
                self._task = asyncio.ensure_future(self._run(tid, tr, tr.take()))
                return

    async def _run(self, tid: str, tr: OffsetTracker, job: RefineJob) -> None:
        try:
            found = await asyncio.to_thread(offset_tracking.estimate, job, tr.params)
        except Exception as e:  # noqa: BLE001 - one bad window must not end the refinement for good
            self._count("refine_errors")
            self._report(f"timesync: refining {tid}'s clock offset failed ({type(e).__name__}: {e}); "
                         f"next try in {tr.params.every_s:g} s of data")
            return
        new_ms = tr.accept(job, found)
        if new_ms is not None:
            self._accepted(tid, tr, new_ms)

    @property
    def busy(self) -> bool:
        return self._task is not None and not self._task.done()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)


def read_scan(payload: bytes) -> tuple[int, float, float, np.ndarray] | None:
    """(stamp ns, angle_min, angle_increment, ranges) of a scan message; None for a bad one."""
    try:
        msg = messages.decode(payload, check=False)
        return (int(msg["stamp_ns"]), float(msg["angle_min"]), float(msg["angle_increment"]),
                messages.f32_array(msg["ranges"]))
    except (messages.MessageError, KeyError, TypeError, ValueError):
        return None


async def main(ctx: ServiceContext) -> int:
    site = ctx.site
    params = from_dict(TimesyncParams, site.params("timesync"))
    reference, sensors, where = initial_calibration(ctx)
    refine = params.refine if params.refine is not None else any(s.live for s in site.sensors)
    trackers: dict[str, OffsetTracker] = {}
    subs = []
    # the background models `peopleflow calibrate` saved: published for the other services
    models: dict[str, bg.BackgroundModel | None] = {}
    if site.calibration_file is not None and site.calibration_file.exists():
        from ..io.calibration_file import load_backgrounds

        models.update(load_backgrounds(site.calibration_file, [s.id for s in site.sensors],
                                       lambda line: ctx.report(f"timesync: {line}")))
    if refine and reference in sensors:
        for s in site.sensors[1:]:
            if s.id in sensors and not s.mobile:
                trackers[s.id] = OffsetTracker(s.id, reference, sensors, models, params)
        if trackers:
            for s in site.sensors:
                if s.id == reference or s.id in trackers:
                    subs.append((s.id, ctx.bus.subscribe(ctx.keys.scan(s.id), max_pending=10_000)))
    pub = ctx.bus.publisher(ctx.keys.calibration)
    bg_pubs = {sid: ctx.bus.publisher(ctx.keys.background(sid)) for sid, m in models.items() if m is not None}
    seq = 0
    bg_seq = 0

    def publish_backgrounds() -> None:
        nonlocal bg_seq
        for sid, p in bg_pubs.items():
            m = models[sid]
            assert m is not None
            p.put(messages.make("background", "timesync", bg_seq, time.time_ns(), sensor=sid,
                                angle_min=m.angle_min, angle_increment=m.angle_increment,
                                mean=messages.f32_bytes(m.mean), std=messages.f32_bytes(m.std),
                                count=messages.i32_bytes(m.count)))
        bg_seq += 1

    def publish() -> None:
        nonlocal seq
        msg = messages.make("calibration", "timesync", seq, time.time_ns(), reference=reference,
                            sensors={k: dict(v) for k, v in sensors.items()})
        pub.put(msg)
        seq += 1
        ctx.count("published")

    ctx.announce()
    ctx.counters["from"] = where
    publish()
    publish_backgrounds()

    async def ticker() -> None:
        ticks = 0
        while not ctx.stopping.is_set():
            try:
                await asyncio.wait_for(ctx.stopping.wait(), timeout=params.period_s)
            except TimeoutError:
                publish()
                ticks += 1
                if ticks % max(1, round(params.background_every_s / params.period_s)) == 0:
                    publish_backgrounds()  # for services that join late

    def accepted(tid: str, tr: OffsetTracker, new_ms: float) -> None:
        if ctx.stopping.is_set():
            return
        sensors[tid]["time_offset_ms"] = round(new_ms, 3)
        if tr.drift_ppm is not None:
            sensors[tid]["drift_ppm"] = round(tr.drift_ppm, 3)
        ctx.count("corrections")
        publish()

    live = LiveRefinement(trackers, ctx.report, ctx.count, accepted)

    async def listen(sid: str, sub) -> None:
        async for batch in sub.batches():
            for _, payload in batch:
                scan = read_scan(payload)
                if scan is None:
                    ctx.count("bad_scans")
                    continue
                live.add(sid, *scan)
            live.poll()

    tasks = [asyncio.ensure_future(ticker())] + [asyncio.ensure_future(listen(sid, sub)) for sid, sub in subs]
    try:
        await ctx.stopping.wait()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await live.close()
    return 0

