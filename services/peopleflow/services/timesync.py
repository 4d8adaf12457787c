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
once (and in every later message).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from .. import messages
from ..algorithms import background as bg
from ..algorithms import temporal
from ..algorithms.params import from_dict
from .base import ServiceContext


@dataclass
class TimesyncParams:
    period_s: float = 1.0
    refine: bool | None = None  # None: on when any sensor is live
    window_s: float = 60.0
    every_s: float = 20.0
    max_step_ms: float = 200.0
    min_score: float = 0.2
    gain: float = 0.5
    learn_scans: int = 500
    fg_push_m: float = 0.045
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


class OffsetTracker:
    """Live refinement of one sensor's clock offset against the reference (no bus, no clock).

    Feed every scan of both sensors with `add`; `poll` returns a new offset (ms) when a
    refinement was accepted, else None.
    """

    def __init__(self, sensor: str, reference: str, cal: dict[str, dict[str, float]],
                 models: dict[str, bg.BackgroundModel | None], params: TimesyncParams):
        self.sensor, self.reference, self.params = sensor, reference, params
        self.cal = cal
        self.models = dict(models)
        self.learn: dict[str, list[np.ndarray]] = {reference: [], sensor: []}
        self.buf: dict[str, deque] = {reference: deque(), sensor: deque()}
        self.last_refine_ns: int | None = None
        self.history: list[tuple[float, float]] = []  # (reference time s, accepted offset ms)
        self.drift_ppm: float | None = None

    def add(self, sid: str, stamp_ns: int, angle_min: float, angle_increment: float, ranges: np.ndarray) -> None:
        if sid not in self.buf:
            return
        m = self.models.get(sid)
        if m is None or len(m.mean) != len(ranges):
            self.learn[sid].append(np.asarray(ranges, dtype=np.float32))
            if len(self.learn[sid]) >= self.params.learn_scans:
                self.models[sid] = bg.fit(np.stack(self.learn[sid]), angle_min, angle_increment)
                self.learn[sid] = []
            return
        fg = bg.foreground_mask(m, ranges, k=3.0, min_gap=0.15)
        if not fg.any():
            xy = np.zeros((0, 2))
        else:
            a = angle_min + angle_increment * np.nonzero(fg)[0]
            r = np.asarray(ranges, dtype=np.float64)[fg] + self.params.fg_push_m
            from ..algorithms import icp  # scipy: loaded only once there are scans to align

            c = self.cal.get(sid, {})
            xy = icp.transform(np.column_stack([r * np.cos(a), r * np.sin(a)]),
                               (c.get("x", 0.0), c.get("y", 0.0), c.get("yaw", 0.0)))
        q = self.buf[sid]
        q.append((int(stamp_ns), xy))
        while q and q[-1][0] - q[0][0] > self.params.window_s * 1e9:
            q.popleft()

    def _foreground(self, sid: str) -> temporal.Foreground | None:
        q = self.buf[sid]
        if len(q) < 10:
            return None
        stamps = np.array([s for s, _ in q], dtype=np.int64)
        idx = np.concatenate([np.full(len(xy), i) for i, (_, xy) in enumerate(q)])
        xy = np.vstack([xy for _, xy in q])
        return temporal.Foreground(stamps, idx.astype(np.int64), xy)

    def ready(self) -> bool:
        q = self.buf[self.sensor]
        if not q or not self.buf[self.reference]:
            return False
        newest = q[-1][0]
        if self.last_refine_ns is None:
            return newest - q[0][0] >= min(self.params.every_s, self.params.window_s) * 1e9
        return newest - self.last_refine_ns >= self.params.every_s * 1e9

    def refine(self) -> float | None:
        """Run one refinement now (call when ready(); may take a second: run it off the loop)."""
        q = self.buf[self.sensor]
        self.last_refine_ns = q[-1][0]
        fa, fb = self._foreground(self.reference), self._foreground(self.sensor)
        if fa is None or fb is None:
            return None
        cur_ms = self.cal[self.sensor]["time_offset_ms"]
        try:
            res = temporal.foreground_offset(fa, fb, center_s=cur_ms / 1e3, max_offset_s=self.params.max_step_ms / 1e3,
                                             min_overlap=0.5)
        except ValueError:
            return None
        if res.score < self.params.min_score or res.warnings:
            return None
        new_ms = cur_ms + self.params.gain * (res.offset_ms - cur_ms)
        t_ref_s = float(fb.stamps_ns[-1]) / 1e9 + new_ms / 1e3
        self.history.append((t_ref_s, res.offset_ms))
        if len(self.history) >= 3:
            t, o = np.array(self.history).T
            if np.ptp(t) > 0:
                slope = np.polyfit(t - t[0], o, 1)[0]  # ms per s
                self.drift_ppm = float(slope * 1e3)  # 1 ms/s = 1000 ppm
        return new_ms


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

    async def listen(sid: str, sub) -> None:
        async for batch in sub.batches():
            for _, payload in batch:
                try:
                    msg = messages.decode(payload, check=False)
                    ranges = messages.f32_array(msg["ranges"])
                    stamp = int(msg["stamp_ns"])
                    a0, da = float(msg["angle_min"]), float(msg["angle_increment"])
                except (messages.MessageError, KeyError, TypeError, ValueError):
                    ctx.count("bad_scans")
                    continue
                for tr in trackers.values():
                    tr.add(sid, stamp, a0, da, ranges)
            for tid, tr in trackers.items():
                if tr.ready():
                    new_ms = await asyncio.to_thread(tr.refine)
                    if new_ms is not None and not ctx.stopping.is_set():
                        sensors[tid]["time_offset_ms"] = round(new_ms, 3)
                        if tr.drift_ppm is not None:
                            sensors[tid]["drift_ppm"] = round(tr.drift_ppm, 3)
                        ctx.count("corrections")
                        publish()

    tasks = [asyncio.ensure_future(ticker())] + [asyncio.ensure_future(listen(sid, sub)) for sid, sub in subs]
    try:
        await ctx.stopping.wait()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return 0

