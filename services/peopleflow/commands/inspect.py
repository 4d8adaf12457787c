"""`peopleflow inspect FILE... [--model M] [--topic T] [--csv]`

For each log (each LaserScan topic of a bag) the figures of the crossroads
paper's Table I: time span (ms), number of scans, mean interval (ms), plus beams
per scan, the angles they cover and what the reader met (bad lines, empty lines,
duplicates, stamps going backwards). Bad-line reports go to stderr as
`<path>:<line>: <what>`; the table goes to stdout.

Exit status: 0; 2 when a file is missing or the model unknown (one line on
stderr, nothing read) or when a file could not be read as a log at all.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from ..config import SENSOR_MODELS
from ..io import rosbag
from ..io.records import ReadStats, Scan
from ..io.sources import SourceError, is_rosbag, read_log

COLUMNS = ("log", "topic", "span_ms", "scans", "interval_ms", "beams", "from_deg", "to_deg",
           "bad", "empty", "duplicates", "backwards")


@dataclass
class Row:
    log: str
    topic: str
    stats: ReadStats
    angle_min: float | None = None
    angle_max: float | None = None

    def cells(self) -> list[str]:
        st = self.stats
        span = (st.last_ns - st.first_ns) / 1e6 if st.scans else None
        interval = span / (st.scans - 1) if span is not None and st.scans > 1 else None
        return [
            self.log,
            self.topic or "-",
            "-" if span is None else f"{span:.3f}",
            str(st.scans),
            "-" if interval is None else f"{interval:.3f}",
            str(st.beams),
            _deg(self.angle_min),
            _deg(self.angle_max),
            str(st.bad),
            str(st.empty),
            str(st.duplicates),
            str(st.backwards),
        ]


def _deg(a: float | None) -> str:
    return "-" if a is None else f"{math.degrees(a):.2f}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE", help="logs: SICK CSV, Hokuyo text, CARMEN, ROS 1/2 bag")
    parser.add_argument("--model", help=f"sensor model of text logs ({', '.join(m for m in SENSOR_MODELS if m != 'laserscan')})")
    parser.add_argument("--topic", action="append", help="only this LaserScan topic of a bag (repeatable)")
    parser.add_argument("--csv", action="store_true", help="comma-separated output instead of a table")


def _err(msg: str) -> None:
    print(f"peopleflow inspect: {msg}", file=sys.stderr)


def _report(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _consume(records, row: Row) -> None:
    """Count the records of one log; keep the angles of its widest scan."""
    for rec in records:
        if isinstance(rec, Scan) and (row.angle_min is None or len(rec.ranges) >= row.stats.beams):
            row.angle_min = rec.angle_min
            row.angle_max = rec.angle_min + (len(rec.ranges) - 1) * rec.angle_increment


def inspect_file(path: Path, model: str | None, topics: list[str] | None) -> list[Row]:
    """Rows for one file (one per LaserScan topic of a bag). Raises SourceError/BagError."""
    rows: list[Row] = []
    if is_rosbag(path):
        try:
            have = rosbag.laserscan_topics(path)
        except Exception as e:  # noqa: BLE001 - rosbags' own errors for damaged bags
            raise SourceError(f"{path}: cannot read bag: {e}") from None
        if topics:
            want = [t for t in topics if rosbag.norm_topic(t) in {rosbag.norm_topic(h) for h in have}]
            if not want:
                raise SourceError(f"{path}: no LaserScan topic {', '.join(topics)} (has: {', '.join(have) or 'none'})")
            have = [h for h in have if rosbag.norm_topic(h) in {rosbag.norm_topic(t) for t in want}]
        if not have:
            raise SourceError(f"{path}: no sensor_msgs/LaserScan topic")
        for topic in have:
            row = Row(str(path), topic, ReadStats())
            _consume(rosbag.read_rosbag(path, topic, report=_report, stats=row.stats), row)
            rows.append(row)
        return rows
    row = Row(str(path), "", ReadStats())
    _consume(read_log(path, model=model, report=_report, stats=row.stats), row)
    rows.append(row)
    return rows


def format_table(rows: list[Row], csv: bool = False) -> str:
    table = [list(COLUMNS)] + [r.cells() for r in rows]
    if csv:
        return "\n".join(",".join(c.replace(",", ";") for c in line) for line in table)
    widths = [max(len(line[i]) for line in table) for i in range(len(COLUMNS))]
    out = []
    for line in table:
        # text columns left-aligned, figures right-aligned
        cells = [c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths, strict=True))]
        out.append("  ".join(cells).rstrip())
    return "\n".join(out)


def main(args: argparse.Namespace) -> int:
    if args.model is not None and args.model not in SENSOR_MODELS:
        _err(f"unknown sensor model {args.model!r} (expected one of {', '.join(SENSOR_MODELS)})")
        return 2
    paths = [Path(f) for f in args.files]
    for p in paths:  # all present before anything is read
        if not p.exists():
            _err(f"{p}: file not found")
            return 2
    rows: list[Row] = []
    status = 0
    for p in paths:
        try:
            rows.extend(inspect_file(p, args.model, args.topic))
        except (SourceError, OSError) as e:
            _err(str(e) if isinstance(e, SourceError) else f"{p}: {e}")
            status = 2
    if rows:
        print(format_table(rows, csv=args.csv), flush=True)
    return status
