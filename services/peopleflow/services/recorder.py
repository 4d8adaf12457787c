"""The recorder: everything that crosses the bus into MCAP, plus the contract's CSV outputs.

Subscribes to `pf/<site>/**` and, for every sample:

- writes the payload bytes as received (never re-encoded) to the channel of its
  key in the rotating capture (io/mcap_writer.py; log time = receive time,
  publish time = the message's stamp_ns),
- writes tracks.csv / events.csv / detections.csv rows from tracks, event and
  detections messages (io/csv_outputs.py),
- writes the Foxglove mirror channels (io/foxglove.py),
- acknowledges gated streams it consumes (`ctx.consumed`), so a --fast
  replay never outruns the capture.

A message that does not decode (or lacks the envelope) is still written to its
key's channel, so nothing is lost, counted in `bad_messages` and reported once
per key on stderr. Messages are decoded without schema validation and only
the envelope is checked: producers validate what they publish, and the
recorder must not spend its budget on full schema validation.

It ends a finite run once every producer of the graph (graph.producers) has
published its end marker and the bus has been quiet for DRAIN_QUIET_S (at most
DRAIN_MAX_S after the last end); on SIGTERM / SIGINT it drains the same way.
Then it closes the current file (summary and indexes) and the CSVs.

Options: `ctx.options.out_dir` (default: the current folder); `extra["resume"]`
= True for a restarted recorder (continue the capture numbering and append to
the CSVs instead of starting over; without it an earlier capture in the folder
is moved aside into capture-earlier-<time>/, never deleted, and the CSVs start
over). Site `[recorder]`: flush_s, rotate_mb,
rotate_s, retention_files (config.RecorderConfig), and the raw keys
`zstd_level` (default 1 with --fast, 3 otherwise), `chunk_mb` (1),
`foxglove` (true), `foxglove_scan_hz` (5; 0 = every scan), `fsync` (false).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import graph, messages
from ..errors import UserError
from ..io.csv_outputs import ROW_DECODERS, CsvOutputs
from ..io.foxglove import FoxgloveMirror
from ..io.mcap_writer import CaptureWriter, ChannelSpec, bus_channel
from .base import ServiceContext

DRAIN_QUIET_S = 0.2  # two of the reliable publishers' heartbeats (bus.HEARTBEAT_S): time to recover a lost last sample
DRAIN_MAX_S = 3.0
TICK_S = 0.1  # flush check when no message arrives
COUNTER_EVERY = 256
ACK_EARLY = 64  # acks in one batch that make the recorder publish them at once
CONTROL_KINDS = ("status", "flow")  # traffic that does not count as data when draining

_SENSOR_KINDS = {"scan": "scan", "odom": "odometry", "foreground": "foreground", "background": "background"}
_TOP_KINDS = {"detections": "detections", "tracks": "tracks", "calibration": "calibration",
              "events": "event", "status": "status", "flow": "flow", "end": "end"}


def kind_of_key(rel_key: str) -> str | None:
    """The message kind a key below pf/<site>/ carries by the layout in bus.py (None: unknown key)."""
    parts = rel_key.split("/")
    if parts[0] == "sensor":
        return _SENSOR_KINDS.get(parts[2]) if len(parts) == 3 else None
    return _TOP_KINDS.get(parts[0])


@dataclass
class _Key:
    topic: str
    rel: str
    kind: str | None
    spec: ChannelSpec
    stream: str | None  # gated stream to acknowledge, if the recorder is one of its consumers
    reported: bool = False


class Recorder:
    """The recorder's state and per-message work, separate from the bus loop so it is testable."""

    def __init__(self, ctx: ServiceContext, out_dir: Path):
        self.ctx = ctx
        site = ctx.site
        self.mode = getattr(ctx.options, "graph", "full")
        cfg = site.recorder
        fast = bool(ctx.options.fast)
        resume = bool(ctx.options.extra.get("resume", False))
        self.prefix = ctx.keys.root + "/"
        self._keys: dict[str, _Key] = {}
        self.mirror: FoxgloveMirror | None = None
        if cfg.foxglove:
            poses = {s.id: (s.pose.x, s.pose.y, s.pose.yaw) for s in site.sensors if s.pose is not None}
            self.mirror = FoxgloveMirror(None, poses, scan_hz=cfg.foxglove_scan_hz)
        attachments = []
        if site.path is not None and Path(site.path).is_file():
            attachments.append(("site.toml", "application/toml", Path(site.path).read_bytes()))
        if site.calibration_file is not None and Path(site.calibration_file).is_file():
            attachments.append(("calibration.json", "application/json", Path(site.calibration_file).read_bytes()))
        self.writer = CaptureWriter(
            out_dir,
            flush_s=cfg.flush_s,
            rotate_mb=cfg.rotate_mb,
            rotate_s=cfg.rotate_s,
            retention_files=cfg.retention_files,
            chunk_size=max(4096, int(cfg.chunk_mb * (1 << 20))),
            compression_level=max(-7, min(22, (1 if fast else 3) if cfg.zstd_level is None else cfg.zstd_level)),
            resume=resume,
            fsync=cfg.fsync,
            metadata={"site": site.name, "graph": self.mode, "fast": str(fast).lower()},
            attachments=attachments,
            on_new_file=self.mirror.on_new_file if self.mirror else None,
        )
        if self.writer.stats.moved:
            ctx.report(f"recorder: an earlier capture in {out_dir} ({len(self.writer.stats.moved)} files) "
                       f"was moved to {self.writer.stats.moved[0].parent}")
        self.csv = CsvOutputs(out_dir, mobile=site.reference.mobile, append=resume)
        self.producers = set(graph.producers(site, self.mode))
        self.ended: set[str] = set()
        self.all_ended_at: float | None = None
        self.last_data = time.monotonic()
        self.messages = 0
        self.bad = 0
        self._last_log = 0
        self._unflushed_acks = 0

    def _new_key(self, topic: str, msg: Any) -> _Key:
        rel = topic[len(self.prefix):] if topic.startswith(self.prefix) else topic
        kind = kind_of_key(rel)
        if kind is None and isinstance(msg, dict) and isinstance(msg.get("kind"), str):
            kind = msg["kind"]  # a key outside the documented layout: trust the message
        stream = graph.stream_of(rel)
        if "recorder" not in graph.consumers(self.ctx.site, stream, self.mode):
            stream = None
        k = _Key(topic, rel, kind, bus_channel(topic, kind), stream)
        self._keys[topic] = k
        return k

    def _bad(self, k: _Key, why: str) -> None:
        self.bad += 1
        self.ctx.count("bad_messages")
        if not k.reported:
            k.reported = True
            self.ctx.report(f"recorder: {k.topic}: {why}; recorded as received, counted in bad_messages")

    def handle(self, batch: list[tuple[str, bytes]]) -> None:
        """Record one batch of (key, payload) samples."""
        now = time.time_ns()
        if now < self._last_log:
            now = self._last_log
        self._last_log = now
        write = self.writer.write
        keys = self._keys
        ctx = self.ctx
        data_seen = False
        for topic, payload in batch:
            k = keys.get(topic)
            msg, err = None, None
            typed = ROW_DECODERS.get(k.kind) if k is not None else None
            if typed is not None:
                try:
                    msg = typed(payload)
                except messages.MessageError:  # does not fit: the whole message says what is wrong
                    msg = None
            if msg is None:
                try:
                    msg = messages.decode(payload, check=False)
                except messages.MessageError as e:
                    msg, err = None, str(e)
            if k is None:
                k = self._new_key(topic, msg)
            stamp = 0
            if msg is not None:
                if not isinstance(msg, dict):
                    err = f"message is a {type(msg).__name__}, not a map"
                else:
                    stamp, seq, kind = msg.get("stamp_ns"), msg.get("seq"), msg.get("kind")
                    if type(stamp) is not int or type(seq) is not int or type(kind) is not str:
                        err = "message lacks the envelope (kind, seq, stamp_ns)"
                        stamp = stamp if type(stamp) is int else 0
            write(topic, payload, now, stamp if stamp > 0 else 0, k.spec)
            self.messages += 1
            if err is not None:
                self._bad(k, err)
                continue
            if kind not in CONTROL_KINDS:
                data_seen = True
            try:
                self._use(k, kind, msg, now)
            except (KeyError, TypeError, ValueError, AttributeError) as e:
                self._bad(k, f"{kind} message unusable ({type(e).__name__}: {e})")
            if k.stream is not None:
                ctx.consumed(k.stream, seq)
                self._unflushed_acks += 1
        if self._unflushed_acks >= ACK_EARLY:
            # A big batch: ack at once rather than on the 5 ms timer, so a --fast producer's
            # window refills sooner; small batches leave it to the timer (fewer puts).
            self._unflushed_acks = 0
            ctx.flush_acks()
        if data_seen:
            self.last_data = time.monotonic()
        if self.messages % COUNTER_EVERY < len(batch):
            self.update_counters()
        self.tick()

    def _use(self, k: _Key, kind: str, msg: dict[str, Any], now: int) -> None:
        if kind == "scan":
            if self.mirror is not None:
                self.mirror.on_scan(msg, now)
        elif kind in ("tracks", "event", "detections"):
            self.csv.write(msg)
            if kind == "tracks" and self.mirror is not None:
                self.mirror.on_tracks(msg, now)
        elif kind == "calibration":
            if self.mirror is not None:
                self.mirror.on_calibration(msg, now)
        elif kind == "end":
            src = str(msg.get("source") or k.rel.rsplit("/", 1)[-1])
            self.ended.add(src)
            if self.producers and self.producers <= self.ended and self.all_ended_at is None:
                self.all_ended_at = time.monotonic()

    def tick(self) -> None:
        if self.writer.tick():
            self.csv.flush()

    def update_counters(self) -> None:
        st = self.writer.stats
        self.ctx.counters.update(
            messages=self.messages, bad_messages=self.bad, bytes=st.bytes_in, files=st.files,
            file=self.writer.path.name, channels=len(self._keys),
            tracks_rows=self.csv.rows.get("tracks", 0), events_rows=self.csv.rows.get("event", 0),
            detections_rows=self.csv.rows.get("detections", 0),
        )

    def finished(self) -> bool:
        """A finite run is over: every producer ended and the bus is quiet (or the drain limit passed)."""
        if self.all_ended_at is None:
            return False
        t = time.monotonic()
        return t - self.last_data >= DRAIN_QUIET_S or t - self.all_ended_at >= DRAIN_MAX_S

    def close(self) -> None:
        self.update_counters()
        self.writer.close()
        self.csv.close()


async def main(ctx: ServiceContext) -> int:
    out_dir = Path(ctx.options.out_dir) if ctx.options.out_dir else Path.cwd()
    try:
        rec = Recorder(ctx, out_dir)
    except OSError as e:
        raise UserError(f"cannot write to {out_dir}: {e.strerror or e}") from None
    sub = ctx.bus.subscribe(ctx.keys.everything)
    ctx.announce()

    async def read() -> None:
        async for batch in sub.batches():
            rec.handle(batch)

    reader = asyncio.create_task(read())
    try:
        while True:
            if ctx.stopping.is_set():
                break
            if rec.finished():
                break
            if reader.done():  # the subscription closed under us
                break
            await asyncio.sleep(TICK_S)
            rec.tick()
        if ctx.stopping.is_set():
            # Stopped (SIGTERM): take what is still arriving, until quiet.
            ctx.set_state("draining")
            t0 = time.monotonic()
            while time.monotonic() - t0 < DRAIN_MAX_S and time.monotonic() - rec.last_data < DRAIN_QUIET_S:
                await asyncio.sleep(0.05)
    finally:
        reader.cancel()
        await asyncio.gather(reader, return_exceptions=True)
        failed = reader.exception() if reader.done() and not reader.cancelled() else None
        if failed is None:
            rest = sub.drain_nowait()
            if rest:
                rec.handle(rest)
        ctx.flush_acks()
        try:
            rec.close()
        except OSError as e:
            failed = failed or e
    if isinstance(failed, OSError):  # e.g. the disk is full: nothing more can be kept; the run ends
        raise UserError(f"cannot write to {out_dir}: {failed.strerror or failed}") from None
    if failed is not None:
        raise failed
    ctx.report(
        f"recorder: {rec.messages} messages ({rec.bad} bad) in {rec.writer.stats.files} file(s) in {out_dir}; "
        f"rows: tracks {rec.csv.rows.get('tracks', 0)}, events {rec.csv.rows.get('event', 0)}, "
        f"detections {rec.csv.rows.get('detections', 0)}"
    )
    return 0
