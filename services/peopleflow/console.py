"""The live view of a run on a terminal: services coming up, progress, each event as it happens.

`demo` always shows it; `run` shows it when stderr is a terminal and stays quiet,
line by line, when piped (the events are in events.csv and on the bus).
"""

from __future__ import annotations

import math
import time
from typing import Any, TextIO

PROGRESS_EVERY_S = 2.0


class Console:
    """Called with (key, message) for every status and event message the supervisor sees."""

    def __init__(self, services: list[str], reference: str, out: TextIO,
                 sim_duration: float | None = None, reference_scans: int | None = None):
        self.expected = services
        self.reference = reference
        self.out = out
        self.sim_duration = sim_duration
        self.reference_scans = reference_scans
        self.up: set[str] = set()
        self.t0_ns: int | None = None  # the first event's or scan's stamp: times are shown from it
        self.first_scan_ns: int | None = None
        self.started = time.time()
        self.last_progress = 0.0
        self.tracks = 0
        self.events = 0
        self.frames = 0

    def say(self, line: str) -> None:
        print(line, file=self.out, flush=True)

    def __call__(self, key: str, msg: dict[str, Any]) -> None:
        kind = msg["kind"]
        if kind == "status":
            self._status(msg)
        elif kind == "event":
            self.events += 1
            if self.t0_ns is None:
                self.t0_ns = self.first_scan_ns or msg["stamp_ns"]
            t = (msg["stamp_ns"] - self.t0_ns) / 1e9
            portal = f" via {msg['portal']}" if msg.get("portal") else ""
            self.say(f"  event  t={t:7.2f}s  person {msg['track_id']:>4}  {msg['event']:<5} "
                     f"heading {msg['angle'] / math.pi:+.2f} pi{portal}")

    def _status(self, msg: dict[str, Any]) -> None:
        name = msg["service"]
        if name in self.expected and name not in self.up and msg["state"] in ("running", "draining", "done"):
            self.up.add(name)
            self.say(f"  service up: {name:<10} ({len(self.up)}/{len(self.expected)})")
        counters = msg.get("counters", {})
        if name == "tracking":
            self.frames = int(counters.get("frames", self.frames))
            self.tracks = int(counters.get("tracks", self.tracks))
        if name != self.reference:
            return
        stamp = counters.get("last_stamp_ns")
        if isinstance(stamp, int) and self.first_scan_ns is None:
            self.first_scan_ns = stamp
        now = time.time()
        if now - self.last_progress < PROGRESS_EVERY_S:
            return
        self.last_progress = now
        scans = int(counters.get("scans", 0))
        if self.sim_duration and self.reference_scans:
            shown = f"{min(1.0, scans / self.reference_scans) * self.sim_duration:5.0f} / {self.sim_duration:.0f} s simulated"
        elif isinstance(stamp, int) and self.first_scan_ns is not None:
            data_s = (stamp - self.first_scan_ns) / 1e9
            shown = f"{data_s:7.1f} s of data ({data_s / max(now - self.started, 1e-9):.1f}x real time)"
        else:
            shown = f"{now - self.started:7.1f} s"
        self.say(f"  progress: {shown}  scans={scans} frames={self.frames} people now={self.tracks} events={self.events}")
