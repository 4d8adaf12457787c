"""Device clock -> host clock, from (device time, host receive time) pairs. Pure: no clock read here.

A sensor stamps each scan with its own counter (SICK: microseconds since power-up,
32 bits, wraps every 71.6 min; Hokuyo: milliseconds, 24 bits, wraps every 4.66 h).
The host sees each telegram some time after the device stamped it:

    host_receive = device_time * (1 + drift) + offset + delay,   delay >= min_delay

Delays are positive and spiky (network, scheduler), so a least-squares fit is biased
by the spikes. Like the minimum-delay / convex-hull synchronisers used by ROS laser
drivers (and Olson's "passive solution to the sensor synchronisation problem"), we fit
the line that lies *below* every pair in a sliding window and is as close to them as
possible: maximise the line's value at the window's mean device time subject to
staying below all points. That line is the lower convex hull edge spanning the mean,
so the fit is O(points) and spikes (which lie above) never move it.

To keep the cost flat at 50 Hz we keep one pair per `bucket_s` of device time (the one
with the smallest host - device), so a 2-minute window is ~240 points.

`Unwrapper` turns a wrapping counter into a continuous one and tells a wrap from a
device reset (power cycle, counter reset) by comparing with host time elapsed.
`ClockSync.stamp` maps a device time to the host clock and guarantees strictly
increasing results across wraps, resets and reconnections.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


class Unwrapper:
    """Continuous device time (ns) from a wrapping raw counter (already in ns).

    `unwrap(raw, host_ns)` returns (device_ns, new_epoch). new_epoch is True on the
    first sample and whenever the device clock is discontinuous: it went backwards
    (counter reset) or advanced further than the host clock could explain (reset to
    a value that happens to lie ahead). Within an epoch device_ns never decreases.
    """

    def __init__(self, modulus_ns: int, tolerance_ns: int = 250_000_000, max_drift: float = 1e-3):
        self.modulus = int(modulus_ns)
        self.tolerance = int(tolerance_ns)
        self.max_drift = float(max_drift)
        self.epochs = 0
        self._last_raw: int | None = None
        self._last: int = 0
        # Reference pair with the smallest host - device seen in this epoch: a continuous
        # clock can never get further ahead of it than the host clock did (plus drift).
        self._ref_dev = 0
        self._ref_host = 0

    def reset(self) -> None:
        self._last_raw = None

    def unwrap(self, raw_ns: int, host_ns: int) -> tuple[int, bool]:
        raw = int(raw_ns) % self.modulus
        if self._last_raw is None:
            return self._start(raw, host_ns), True
        advance = (raw - self._last_raw) % self.modulus
        # A small step backwards is a counter reset, not a near-full wrap.
        if advance > self.modulus - min(self.modulus // 4, 10 * self.tolerance):
            return self._start(raw, host_ns), True
        dev = self._last + advance
        host_span = host_ns - self._ref_host
        # Silent for longer than a whole wrap (a long disconnection): the host clock says
        # how many full turns the counter made meanwhile.
        behind = host_span - (dev - self._ref_dev)
        if behind > self.modulus // 2:
            dev += round(behind / self.modulus) * self.modulus
        if dev - self._ref_dev > host_span + self.tolerance + self.max_drift * abs(host_span):
            return self._start(raw, host_ns), True
        self._last_raw, self._last = raw, dev
        if host_ns - dev < self._ref_host - self._ref_dev:
            self._ref_dev, self._ref_host = dev, host_ns
        return dev, False

    def follow(self, raw_ns: int) -> int:
        """Unwrap a second counter of the same clock that lags the last unwrapped one
        (e.g. SICK's scan time vs its transmission time)."""
        assert self._last_raw is not None
        lag = (self._last_raw - int(raw_ns)) % self.modulus
        if lag > self.modulus // 2:  # slightly ahead instead of behind
            lag -= self.modulus
        return self._last - lag

    def _start(self, raw: int, host_ns: int) -> int:
        self.epochs += 1
        self._last_raw, self._last = raw, raw
        self._ref_dev, self._ref_host = raw, host_ns
        return raw


@dataclass(frozen=True)
class Fit:
    """host = device + offset_ns + slope * (device - x0_ns)."""

    x0_ns: int
    offset_ns: float
    slope: float

    def at(self, device_ns: int) -> float:
        return device_ns + self.offset_ns + self.slope * (device_ns - self.x0_ns)


class ClockSync:
    """Minimum-delay linear fit of device -> host over a sliding window.

    Feed pairs with `update(device_ns, host_ns)` (device time continuous, see
    Unwrapper); map with `to_host(device_ns)`; or do both and get a strictly
    increasing stamp with `stamp(...)`. `reset()` starts a new device epoch but
    keeps the monotonic floor, so stamps keep increasing across resets.
    """

    def __init__(
        self,
        window_s: float = 120.0,
        bucket_s: float = 0.5,
        min_span_s: float = 10.0,
        max_drift_ppm: float = 1000.0,
        jitter_n: int = 250,
    ):
        self.window_ns = int(window_s * 1e9)
        self.bucket_ns = max(1, int(bucket_s * 1e9))
        self.min_span_ns = int(min_span_s * 1e9)
        self.max_slope = max_drift_ppm * 1e-6
        self._residuals: deque[float] = deque(maxlen=jitter_n)
        self._last_stamp: int | None = None
        self.reset()

    def reset(self) -> None:
        # (bucket index, device_ns, host - device) of closed buckets, oldest first.
        self._buckets: deque[tuple[int, int, int]] = deque()
        self._cur: tuple[int, int, int] | None = None
        self._fit: Fit | None = None
        self._latest_dev = 0
        self._residuals.clear()

    # -- estimation -------------------------------------------------------

    def update(self, device_ns: int, host_ns: int) -> None:
        device_ns, host_ns = int(device_ns), int(host_ns)
        y = host_ns - device_ns
        b = device_ns // self.bucket_ns
        refit = self._fit is None
        if self._cur is None or b != self._cur[0]:
            if self._cur is not None:
                self._buckets.append(self._cur)
                refit = True
            self._cur = (b, device_ns, y)
        elif y < self._cur[2]:
            self._cur = (b, device_ns, y)
        self._latest_dev = max(self._latest_dev, device_ns)
        while self._buckets and self._buckets[0][1] < self._latest_dev - self.window_ns:
            self._buckets.popleft()
            refit = True
        if not refit and self._fit is not None and y < self._fit.at(device_ns) - device_ns:
            refit = True  # a pair below the line: the line must come down
        if refit:
            self._fit = self._solve()
        self._residuals.append(y - (self._fit.at(device_ns) - device_ns))

    def _solve(self) -> Fit:
        pts = [(d, y) for _, d, y in self._buckets]
        if self._cur is not None:
            pts.append((self._cur[1], self._cur[2]))
        x0 = pts[-1][0]
        lowest = min(y for _, y in pts)
        if len(pts) < 3 or pts[-1][0] - pts[0][0] < self.min_span_ns:
            return Fit(x0, float(lowest), 0.0)
        # Lower convex hull of (device, host - device), points already sorted by device.
        hull: list[tuple[int, int]] = []
        for p in pts:
            while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0:
                hull.pop()
            hull.append(p)
        mean_x = sum(d for d, _ in pts) / len(pts)
        for (xa, ya), (xb, yb) in zip(hull, hull[1:], strict=False):
            if xa <= mean_x <= xb and xb > xa:
                slope = (yb - ya) / (xb - xa)
                if abs(slope) > self.max_slope:
                    break
                return Fit(x0, ya + slope * (x0 - xa), slope)
        return Fit(x0, float(lowest), 0.0)

    # -- mapping ----------------------------------------------------------

    def to_host(self, device_ns: int) -> int:
        if self._fit is None:
            raise ValueError("ClockSync has no pairs yet")
        return int(round(self._fit.at(int(device_ns))))

    def stamp(self, device_ns: int, host_ns: int, sync_device_ns: int | None = None) -> int:
        """Update with (sync_device_ns or device_ns, host_ns), map device_ns, return a stamp
        that is not after the host receive time and strictly after the previous stamp."""
        self.update(device_ns if sync_device_ns is None else sync_device_ns, host_ns)
        t = min(self.to_host(device_ns), int(host_ns))
        if self._last_stamp is not None and t <= self._last_stamp:
            t = self._last_stamp + 1
        self._last_stamp = t
        return t

    @property
    def last_stamp(self) -> int | None:
        return self._last_stamp

    @property
    def offset_ms(self) -> float:
        """host - device at the latest device time, milliseconds (includes the minimum delay)."""
        if self._fit is None:
            return math.nan
        return (self._fit.at(self._latest_dev) - self._latest_dev) / 1e6

    @property
    def drift_ppm(self) -> float:
        return math.nan if self._fit is None else self._fit.slope * 1e6

    @property
    def jitter_ms(self) -> float:
        """Standard deviation of the delays above the fitted line, milliseconds."""
        n = len(self._residuals)
        if n < 2:
            return 0.0 if n else math.nan
        m = sum(self._residuals) / n
        return math.sqrt(sum((r - m) ** 2 for r in self._residuals) / (n - 1)) / 1e6


def _cross(o: tuple[int, int], a: tuple[int, int], b: tuple[int, int]) -> float:
    return float(a[0] - o[0]) * float(b[1] - o[1]) - float(a[1] - o[1]) * float(b[0] - o[0])
