"""The host clocks that time data, and their compression for soak runs.

Data time on a host comes from here: a driver's receive times (monotonic) and its anchor
onto the wall clock, the recorder's log times, file rotation and file ages for retention,
a fake sensor's device counter. Scheduling (sleeps, timeouts, heartbeats, restarts) stays
on the real clocks.

`PEOPLEFLOW_TIME_SCALE = "S@MONO_NS@WALL_NS"` runs both clocks S times faster than the
real ones from that shared origin (the real monotonic and wall clocks, in ns, when the
soak began), in every process that has it: sensors still send at their real rates, but
each scan is S times further from the last in data time, so a run goes through the
counter wrap-arounds, clock drift, rotations and retention of a week in an hour
(tools/soak.py, tests/test_soak.py). Unset, on every real site, these are `time`'s own.
"""

from __future__ import annotations

import os
import time

ENV = "PEOPLEFLOW_TIME_SCALE"


def _parse(value: str) -> tuple[float, int, int]:
    try:
        scale, mono0, wall0 = value.split("@")
        s = float(scale)
        if not s > 0:
            raise ValueError
        return s, int(mono0), int(wall0)
    except ValueError:
        raise SystemExit(f"peopleflow: {ENV}={value!r}: expected SCALE@MONOTONIC_NS@WALL_NS with SCALE > 0") from None


SCALE, _MONO0, _WALL0 = _parse(os.environ[ENV]) if os.environ.get(ENV) else (1.0, 0, 0)


def compressed(scale: float) -> str:
    """The value of ENV that starts a `scale` times faster clock now."""
    return f"{scale:g}@{time.monotonic_ns()}@{time.time_ns()}"


def monotonic_ns() -> int:
    if SCALE == 1.0:
        return time.monotonic_ns()
    return _MONO0 + int((time.monotonic_ns() - _MONO0) * SCALE)


def time_ns() -> int:
    if SCALE == 1.0:
        return time.time_ns()
    return _WALL0 + int((time.time_ns() - _WALL0) * SCALE)


def wall() -> float:
    return time_ns() / 1e9

