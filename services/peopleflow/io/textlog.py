"""What the line-per-scan text readers (SICK CSV, Hokuyo text, CARMEN) share.

- `open_text`: stream a plain or gzip'd text file line by line (memory stays flat).
- `ScanGate`: the contract's rules for bad lines, duplicates and stamps going
  backwards, with the report line format `<path>:<1-based line>: <what>`.
"""

from __future__ import annotations

import gzip
import heapq
import io
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from .records import Odom, ReadStats, Scan

Report = Callable[[str], None]
MAX_PROBLEMS = 20  # report lines kept in ReadStats.problems for summaries


def open_text(path: str | Path) -> TextIO:
    """Open a log for streaming text; gzip'd files are recognised by their magic bytes.

    Undecodable bytes become U+FFFD so that a damaged line is reported as a bad
    line instead of ending the whole read with a UnicodeDecodeError.
    """
    p = Path(path)
    with open(p, "rb") as f:
        magic = f.read(2)
    if magic == b"\x1f\x8b":
        return io.TextIOWrapper(gzip.open(p, "rb"), encoding="utf-8", errors="replace", newline=None)
    return open(p, encoding="utf-8", errors="replace", newline=None)


class ScanGate:
    """Decides per record whether and when it goes out; counts and reports what does not.

    Stamps out of the gate never decrease (replayers and time sync rely on a
    monotone stream). With `reorder_ns` = 0 (the SICK / Hokuyo readers) a scan
    older than the last one out is skipped and reported. With a window > 0 (bags,
    CARMEN: several publishers, jittery IPC stamps) records are held back that long
    in stamp time and re-sorted, so a late scan is reported and reordered; only one
    later than the window is skipped. An exact repeat of the previous scan (same
    stamp, same ranges) is skipped and reported as a duplicate. Odom records pass
    through in order and are never counted as scans.
    """

    def __init__(
        self, label: str, report: Report | None, stats: ReadStats | None, reorder_ns: int = 0
    ) -> None:
        self.label = label
        self.report_fn = report
        self.stats = stats if stats is not None else ReadStats()
        self.reorder_ns = reorder_ns
        self.last: Scan | None = None  # last scan out
        self.last_ns: int | None = None  # last record out
        self.newest: Scan | None = None  # newest scan pushed (reorder mode)
        self.newest_ns: int | None = None
        self._heap: list[tuple[int, int, Scan | Odom]] = []
        self._seq = 0

    def report(self, line: int, what: str) -> None:
        text = f"{self.label}:{line}: {what}"
        if len(self.stats.problems) < MAX_PROBLEMS:
            self.stats.problems.append(text)
        if self.report_fn is not None:
            self.report_fn(text)

    def bad(self, line: int, what: str) -> None:
        self.stats.bad += 1
        self.report(line, what)

    def _backwards(self, scan: Scan, ref: Scan, action: str) -> None:
        self.stats.backwards += 1
        self.report(
            scan.line,
            f"time stamp goes backwards by {(ref.stamp_ns - scan.stamp_ns) / 1e6:.3f} ms "
            f"(line {ref.line}); scan {action}",
        )

    def accept(self, scan: Scan) -> bool:
        """Immediate mode: True if `scan` goes out now (it is then counted)."""
        last = self.last
        if last is not None:
            if scan.stamp_ns < last.stamp_ns:
                self._backwards(scan, last, "skipped")
                return False
            if self._duplicate(scan, last):
                return False
        self._out(scan)
        return True

    def _duplicate(self, scan: Scan, last: Scan) -> bool:
        if (
            scan.stamp_ns == last.stamp_ns
            and scan.ranges.shape == last.ranges.shape
            and np.array_equal(scan.ranges, last.ranges, equal_nan=True)
        ):
            self.stats.duplicates += 1
            self.report(scan.line, f"duplicate of line {last.line}; scan skipped")
            return True
        return False

    def _out(self, scan: Scan) -> None:
        st = self.stats
        self.last = scan
        self.last_ns = scan.stamp_ns
        st.scans += 1
        if st.first_ns is None:
            st.first_ns = scan.stamp_ns
        st.last_ns = scan.stamp_ns
        st.beams = max(st.beams, len(scan.ranges))

    def push(self, rec: Scan | Odom) -> Iterator[Scan | Odom]:
        """Reorder mode: take one record, yield those whose time has come (in stamp order)."""
        if self.reorder_ns <= 0:
            if isinstance(rec, Scan):
                if self.accept(rec):
                    yield rec
            elif self.last_ns is None or rec.stamp_ns >= self.last_ns:
                self.last_ns = rec.stamp_ns
                yield rec
            return
        stamp = rec.stamp_ns
        if self.last_ns is not None and stamp < self.last_ns:
            # later than the window: it can no longer be put in its place
            if isinstance(rec, Scan):
                self._backwards(rec, self.last if self.last is not None else rec, "skipped")
            return
        if isinstance(rec, Scan):
            if self.newest is not None and stamp < self.newest.stamp_ns:
                self._backwards(rec, self.newest, "reordered")
            if self.newest is None or stamp >= self.newest.stamp_ns:
                self.newest = rec
        self.newest_ns = stamp if self.newest_ns is None else max(self.newest_ns, stamp)
        self._seq += 1
        heapq.heappush(self._heap, (stamp, self._seq, rec))
        while self._heap and self._heap[0][0] < self.newest_ns - self.reorder_ns:
            yield from self._pop()

    def drain(self) -> Iterator[Scan | Odom]:
        """Reorder mode: the records still held back, at the end of the input."""
        while self._heap:
            yield from self._pop()

    def _pop(self) -> Iterator[Scan | Odom]:
        rec = heapq.heappop(self._heap)[2]
        if isinstance(rec, Scan):
            if self.last is not None and self._duplicate(rec, self.last):
                return
            self._out(rec)
        else:
            self.last_ns = rec.stamp_ns
        yield rec
