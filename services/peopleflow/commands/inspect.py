"""`peopleflow inspect FILE... [--model M] [--topic T] [--csv]`

For each log (each LaserScan topic of a bag, each sensor scan channel of a
capture) the figures of the crossroads paper's Table I: time span (ms), number
of scans, mean interval (ms), plus beams per scan, the angles they cover and
what the reader met (bad lines, empty lines, duplicates, stamps going
backwards). Bad-line reports go to stderr as `<path>:<line>: <what>`; the table
goes to stdout.

FILE may be a SICK CSV or Hokuyo text log, a CARMEN log, a ROS 1 bag or ROS 2
bag folder, or a peopleflow capture (`capture.mcap`, or a folder of rotated
capture files read as one). For a capture, each channel whose topic ends in
`/<sensor>/scan` gets a row of the table (`bad`: scan messages that do not
decode, `empty`: scans with no beams; reports name the message as
`<path>:<topic>:<n>: <what>`, n counting that channel's messages), and a second
table after a blank line gives the message count of every other channel
(detections, tracks, events, status...).

A file is not read as a log when nothing in it is a scan: when its first 20
non-empty lines all fail to parse (one header line aside), or no line at all
gives a scan. That is ONE line on stderr naming the file and the formats
expected, never one report per line. A log with a few bad lines among good ones
has each reported and counted, and its figures shown.

Exit status: 0 when every file was read; 2 (one line on stderr for each file in
question, the figures of the other files still printed) when a file is not a
recognised log, is empty (no scans: there are no figures to give), is an MCAP
file that is not a peopleflow capture, or is a capture cut short or damaged
(the figures then stop at the damage; `peopleflow recover` repairs the file).
Also 2, nothing read, when a file is missing or the model unknown.
"""

from __future__ import annotations

import argparse
import math
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from ..config import SENSOR_MODELS
from ..io import rosbag
from ..io.records import ReadStats, Scan
from ..io.sources import SourceError, is_rosbag, read_log, sniff_format
from ..io.textlog import ScanGate, open_text

COLUMNS = ("log", "topic", "span_ms", "scans", "interval_ms", "beams", "from_deg", "to_deg",
           "bad", "empty", "duplicates", "backwards")
CHANNEL_COLUMNS = ("log", "topic", "kind", "messages")
EXPECTED = "SICK CSV, Hokuyo text, CARMEN, ROS 1/2 bag or peopleflow capture .mcap"
NOT_A_LOG_LINES = 20  # this many bad lines before any scan (a header line aside): not a log
FORMAT_NAMES = {"sick_csv": "SICK CSV", "hokuyo_text": "Hokuyo text", "carmen": "CARMEN"}
# io.capture.MAGIC; the capture reader (mcap, zstandard, msgpack) is imported only for captures
MCAP_MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "msgpack"  # io.mcap_writer.MESSAGE_ENCODING: the encoding of peopleflow's channels

EPILOG = """\
formats: SICK CSV, Hokuyo text, CARMEN (.log, .gz, .zip), ROS 1 .bag or ROS 2 bag
folder, peopleflow capture (.mcap, or a folder of rotated capture files).

For a capture: one row per sensor scan channel (topic ending /<sensor>/scan), then,
after a blank line, a table (log, topic, kind, messages) of every other channel.

A file in which nothing is a scan (its first 20 non-empty lines fail to parse, or
no line gives a scan) is reported in ONE line on stderr, not one line per line.
An empty file (no bytes, or blank lines only) is one line "empty: no scans".

exit status: 0 all read; 2 when a file is not a recognised log, is empty, is an
MCAP that is not a peopleflow capture, or is a capture cut short or damaged
(figures up to the damage are printed; `peopleflow recover FILE` repairs it) -
the other files' figures are still printed; 2 with nothing read when a file is
missing or --model unknown.
"""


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


@dataclass
class ChannelRow:
    """A capture channel that is not a sensor's scans: its message count."""

    log: str
    topic: str
    kind: str
    messages: int = 0

    def cells(self) -> list[str]:
        return [self.log, self.topic, self.kind or "-", str(self.messages)]


@dataclass
class Inspection:
    """What one FILE gave: table rows, channel rows, and one-line problems (each makes the exit status 2)."""

    rows: list[Row] = field(default_factory=list)
    channels: list[ChannelRow] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


def _deg(a: float | None) -> str:
    return "-" if a is None else f"{math.degrees(a):.2f}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="logs: SICK CSV, Hokuyo text, CARMEN, ROS 1/2 bag, peopleflow capture (.mcap or folder)")
    parser.add_argument("--model", help=f"sensor model of text logs ({', '.join(m for m in SENSOR_MODELS if m != 'laserscan')})")
    parser.add_argument("--topic", action="append",
                        help="only this LaserScan topic of a bag, or channels of a capture whose topic ends so "
                             "(sick, sick/scan, detections; repeatable)")
    parser.add_argument("--csv", action="store_true", help="comma-separated output instead of a table")


def _err(msg: str) -> None:
    print(f"peopleflow inspect: {msg}", file=sys.stderr)


def _report(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _widest(rec: object, row: Row) -> None:
    """Keep the angles of the widest scan of a log."""
    if isinstance(rec, Scan) and (row.angle_min is None or len(rec.ranges) >= row.stats.beams):
        row.angle_min = rec.angle_min
        row.angle_max = rec.angle_min + (len(rec.ranges) - 1) * rec.angle_increment


def _consume(records, row: Row) -> None:
    """Count the records of one log; keep the angles of its widest scan."""
    for rec in records:
        _widest(rec, row)


def _is_mcap(path: Path) -> bool:
    if path.suffix.lower() == ".mcap":
        return True
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def _blank(path: Path) -> bool:
    """No bytes, or whitespace only (a gzip'd file is looked into)."""
    if path.stat().st_size == 0:
        return True
    if zipfile.is_zipfile(path):
        return False
    with open_text(path) as f:
        while chunk := f.read(65536):
            if chunk.strip():
                return False
    return True


def _not_a_log(path: Path, why: str = "") -> str:
    return f"{path}: not a recognised log (expected {EXPECTED})" + (f": {why}" if why else "")


def inspect_path(path: Path, model: str | None, topics: list[str] | None) -> Inspection:
    """What one FILE gives. Raises SourceError (one line) when it cannot be read at all."""
    if path.is_dir():
        from ..io.capture import capture_files

        if is_rosbag(path):
            return Inspection(rows=_inspect_bag(path, topics))
        if capture_files(path):
            return inspect_capture(path, topics)
        raise SourceError(f"{path}: a folder, but neither a ROS 2 bag (no metadata.yaml) nor a capture (no .mcap files)")
    if _blank(path):
        return Inspection(errors=[f"{path}: empty: no scans"])
    if _is_mcap(path):
        return inspect_capture(path, topics)
    if is_rosbag(path):
        return Inspection(rows=_inspect_bag(path, topics))
    return _inspect_text(path, model)


def _inspect_bag(path: Path, topics: list[str] | None) -> list[Row]:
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
    rows = []
    for topic in have:
        row = Row(str(path), topic, ReadStats())
        _consume(rosbag.read_rosbag(path, topic, report=_report, stats=row.stats), row)
        rows.append(row)
    return rows


class _NotALog(Exception):
    pass


def _text_format(path: Path, model: str | None) -> str:
    """The reader read_log will take (sniffed, then as the model says)."""
    fmt = sniff_format(path)
    if model == "sick_lms1xx" and fmt == "hokuyo_text":
        return "sick_csv"
    if model == "hokuyo_utm30lx" and fmt == "sick_csv":
        return "hokuyo_text"
    return fmt


def _inspect_text(path: Path, model: str | None) -> Inspection:
    """A text log. Reports are held back until its first record: a file whose first
    NOT_A_LOG_LINES non-empty lines all fail (or that gives no scan) is one line."""
    try:
        fmt = _text_format(path, model)
    except SourceError as e:
        try:
            open_text(path).close()
        except OSError:
            raise e from None  # unreadable: sniff_format's own line
        return Inspection(errors=[_not_a_log(path, "nothing in it looks like a scan line")])
    name = FORMAT_NAMES.get(fmt, fmt)
    row = Row(str(path), "", ReadStats())
    st = row.stats
    held: list[str] = []
    started = [False]

    def report(line: str) -> None:
        if started[0]:
            _report(line)
            return
        held.append(line)
        if st.bad >= NOT_A_LOG_LINES and st.lines - st.empty - st.bad <= 1:
            raise _NotALog

    def first_problem() -> str:
        line = held[0] if held else ""
        prefix = f"{path}:"
        return f"line {line[len(prefix):]}" if line.startswith(prefix) else line

    try:
        for rec in read_log(path, model=model, report=report, stats=st):
            if not started[0]:
                started[0] = True
                for line in held:
                    _report(line)
                held.clear()
            _widest(rec, row)
    except _NotALog:
        return Inspection(errors=[_not_a_log(
            path, f"its first {st.lines - st.empty} non-empty lines do not read as {name} ({first_problem()})")])
    if st.scans == 0:
        if st.bad:
            why = f"none of its {st.lines - st.empty} non-empty lines reads as {name} ({first_problem()})"
        else:
            why = f"none of its {st.lines - st.empty} non-empty lines is a laser scan (read as {name})"
        return Inspection(errors=[_not_a_log(path, why)])
    return Inspection(rows=[row])


# --- captures ----------------------------------------------------------------------------


def _topic_wanted(topic: str, topics: list[str] | None) -> bool:
    if not topics:
        return True
    t = topic.strip("/")
    return any(t == w.strip("/") or t.endswith("/" + w.strip("/")) or t.endswith(f"/{w.strip('/')}/scan")
               for w in topics)


def _is_scan_channel(ch) -> bool:
    return (ch.message_encoding == MESSAGE_ENCODING and ch.topic.endswith("/scan")
            and ch.schema_name in ("scan", "scan_compact", ""))  # scan_compact: io/scan_layout.py


class _ScanChannel:
    """The figures of one sensor scan channel, counted as the text readers count lines."""

    def __init__(self, log: str, topic: str) -> None:
        from .. import messages
        from ..io.scan_layout import scan_ranges

        self.decode, self.message_error, self.scan_ranges = messages.decode, messages.MessageError, scan_ranges
        self.row = Row(log, topic, ReadStats())
        self.gate = ScanGate(f"{log}:{topic}", _report, self.row.stats)
        self.n = 0

    def add(self, data: bytes) -> None:
        self.n += 1
        st = self.row.stats
        st.lines += 1
        try:
            msg = self.decode(data, check=False)
            if not isinstance(msg, dict):
                raise ValueError("not a map")
            if msg.get("kind") != "scan":
                raise ValueError(f"a {msg.get('kind')!r} message, not a scan")
            ranges = self.scan_ranges(msg)  # float32 ranges, or a compact record's, bit for bit
            scan = Scan(stamp_ns=int(msg["stamp_ns"]), angle_min=float(msg["angle_min"]),
                        angle_increment=float(msg["angle_increment"]), ranges=ranges,
                        range_max=float(msg.get("range_max", float("nan"))), line=self.n)
        except (self.message_error, KeyError, TypeError, ValueError) as e:
            self.gate.bad(self.n, f"no field {e}" if isinstance(e, KeyError) else str(e))
            return
        if len(ranges) == 0:
            st.empty += 1
            return
        if self.gate.accept(scan):
            _widest(scan, self.row)


def inspect_capture(path: Path, topics: list[str] | None) -> Inspection:
    """A peopleflow capture (one MCAP file or a folder of rotated ones, read as one)."""
    from ..io.capture import CaptureError, CaptureReader, capture_files

    out = Inspection()
    log = str(path)
    scans: dict[str, _ScanChannel] = {}
    others: dict[str, ChannelRow] = {}
    encodings: set[str] = set()
    peopleflow = False
    any_channel = False
    for f in capture_files(path):
        rd = CaptureReader(f)
        try:
            for kind, r in rd.records():
                if kind == "message":
                    ch = r.channel
                    if ch.topic in scans:
                        scans[ch.topic].add(r.data)
                    elif ch.topic in others:
                        others[ch.topic].messages += 1
                elif kind == "channel":
                    any_channel = True
                    encodings.add(r.message_encoding)
                    if r.message_encoding == MESSAGE_ENCODING:
                        peopleflow = True
                    if not _topic_wanted(r.topic, topics) or r.topic in scans or r.topic in others:
                        continue
                    if _is_scan_channel(r):
                        scans[r.topic] = _ScanChannel(log, r.topic)
                    else:
                        others[r.topic] = ChannelRow(log, r.topic, r.schema_name)
                elif kind == "header" and r.library.startswith("peopleflow"):
                    peopleflow = True
        except CaptureError as e:
            out.errors.append(f"{e}; not a recognised log (expected {EXPECTED})")
            continue
        if rd.truncated:
            what = "the figures stop there" if rd.messages else "nothing readable before it"
            out.errors.append(f"{rd.error}: {what}; `peopleflow recover {f}` rewrites it as a valid indexed file")
        elif rd.corrupt_chunks:
            out.errors.append(f"{rd.error} ({rd.corrupt_chunks} corrupt chunk(s) skipped in all); "
                              f"`peopleflow recover {f}` rewrites it without them")
    if any_channel and not peopleflow:
        enc = ", ".join(sorted(encodings))
        hint = "; a ROS 2 bag is read from its folder, with metadata.yaml" if "cdr" in encodings else ""
        return Inspection(errors=[f"{path}: an MCAP file but not a peopleflow capture "
                                  f"(messages encoded {enc}, not {MESSAGE_ENCODING}){hint}"])
    if topics and any_channel and not scans and not others:
        raise SourceError(f"{path}: no channel {', '.join(topics)} in this capture")
    out.rows = [c.row for c in scans.values()]
    out.channels = list(others.values())
    if peopleflow and not out.rows and not out.channels and not out.errors:
        out.errors.append(f"{path}: a peopleflow capture with no messages: no scans")
    return out


# --- output ------------------------------------------------------------------------------


def format_table(rows: list, csv: bool = False, columns: tuple[str, ...] = COLUMNS, text_columns: int = 2) -> str:
    table = [list(columns)] + [r.cells() for r in rows]
    if csv:
        return "\n".join(",".join(c.replace(",", ";") for c in line) for line in table)
    widths = [max(len(line[i]) for line in table) for i in range(len(columns))]
    out = []
    for line in table:
        # text columns left-aligned, figures right-aligned
        cells = [c.ljust(w) if i < text_columns else c.rjust(w)
                 for i, (c, w) in enumerate(zip(line, widths, strict=True))]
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
    channels: list[ChannelRow] = []
    status = 0
    for p in paths:
        try:
            got = inspect_path(p, args.model, args.topic)
        except (SourceError, OSError) as e:
            _err(str(e) if isinstance(e, SourceError) else f"{p}: {e}")
            status = 2
            continue
        rows.extend(got.rows)
        channels.extend(got.channels)
        for line in got.errors:
            _err(line)
            status = 2
    if rows:
        print(format_table(rows, csv=args.csv), flush=True)
    if channels:
        if rows:
            print()
        print(format_table(channels, csv=args.csv, columns=CHANNEL_COLUMNS, text_columns=3), flush=True)
    return status
