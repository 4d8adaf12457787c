"""Read captures: the messages of one MCAP file or of a rotated capture folder.

    for topic, msg, log_time_ns in read_capture("out/"):        # decoded dicts
        ...
    for m in iter_raw("out/capture.mcap"):                     # RawMessage, payload bytes
        ...

Readers hand out what crossed the bus: a scan or tracks message the recorder stored
compact (`[recorder] compact = true`: ranges as integer millimetres, delta coded,
tracks as integer columns, io/scan_layout.py) comes back as the message it was made
from, byte for byte, so old and compact captures read (and replay) alike. What a
compact capture leaves out (foreground messages, the fused points and free space of
detections, the Foxglove mirrors) is not there to read: a replay of its scans
recomputes it.

Reading is a tolerant stream read, record by record, in file order (which is
log-time order for the recorder's files): a file cut short by a crash (no
summary, a cut final chunk) yields every message up to the damage and reports
it once on stderr, never raises; `peopleflow recover` rewrites such a file.
A chunk that is complete but corrupt (CRC or zstd error) is skipped and
counted, and reading goes on with the next record.

The record parser is written here (struct.unpack_from over each decompressed
chunk) rather than taken from mcap's StreamReader because that one costs
~70 us a message in Python; this one is a few microseconds, which the MCAP
replayer needs to replay faster than real time.
"""

from __future__ import annotations

import struct
import sys
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from .. import messages
from ..errors import UserError
from . import scan_layout
from .mcap_writer import BASE_NAME, MESSAGE_ENCODING, capture_set
from .records import Odom, Scan

try:  # lz4 chunks come only from foreign writers; optional
    import lz4.frame as _lz4  # type: ignore
except ImportError:  # pragma: no cover
    _lz4 = None

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HDR = struct.Struct("<QQQI")  # start, end, uncompressed size, crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class CaptureError(UserError, ValueError):
    """Not an MCAP file at all (bad magic, unreadable)."""


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str]


@dataclass(frozen=True)
class RawMessage:
    channel: ChannelInfo
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic


@dataclass
class CaptureStats:
    files: int = 0
    messages: int = 0
    bad: int = 0  # messages that did not decode (read_capture)
    corrupt_chunks: int = 0
    truncated: list[str] = field(default_factory=list)  # one line per damaged file
    problems: list[str] = field(default_factory=list)


def capture_files(path: str | Path, base: str = BASE_NAME) -> list[Path]:
    """A file -> [file]; a folder -> its capture set in recording order (capture.mcap, capture-0001.mcap, ...)."""
    p = Path(path)
    if p.is_dir():
        files = capture_set(p, base)
        if not files:
            files = sorted(x for x in p.glob("*.mcap") if x.is_file())
        return files
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such capture")
    return [p]


class CaptureReader:
    """Stream-read one MCAP file record by record, tolerant of a cut end.

    `records()` yields ("schema", Schema), ("channel", ChannelInfo),
    ("message", RawMessage), ("attachment", Attachment), ("metadata",
    Metadata) and ("header", Header) in file order and stops at the data end,
    at the footer, or at the first damaged record (then `truncated` is True and
    `error` says where).
    """

    def __init__(self, path: str | Path, validate_crc: bool = False):
        self.path = Path(path)
        self.validate_crc = validate_crc
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self._pending_channels: dict[int, Channel] = {}
        self.truncated = False
        self.complete = False  # reached the data end / footer
        self.error: str | None = None
        self.messages = 0
        self.corrupt_chunks = 0
        self._dctx = zstandard.ZstdDecompressor()

    def _channel(self, ch: Channel) -> ChannelInfo:
        sch = self.schemas.get(ch.schema_id)
        info = ChannelInfo(
            ch.id, ch.topic, ch.message_encoding, ch.schema_id if sch else 0,
            sch.name if sch else "", sch.encoding if sch else "", bytes(sch.data) if sch else b"",
            dict(ch.metadata),
        )
        self.channels[ch.id] = info
        return info

    def _on_schema(self, body: bytes):
        s = Schema.read(ReadDataStream(BytesIO(body)))
        if s.id not in self.schemas:
            self.schemas[s.id] = s
            return ("schema", s)
        return None

    def _on_channel(self, body: bytes):
        c = Channel.read(ReadDataStream(BytesIO(body)))
        if c.id not in self.channels:
            return ("channel", self._channel(c))
        return None

    def _message(self, buf, start: int, length: int) -> tuple[str, RawMessage] | None:
        cid, seq, log, pub = _MSG.unpack_from(buf, start)
        ch = self.channels.get(cid)
        if ch is None:  # a message of an undeclared channel: unreadable, skip
            return None
        self.messages += 1
        return ("message", RawMessage(ch, log, pub, seq, bytes(buf[start + 22:start + length])))

    def _chunk_records(self, body: bytes) -> Iterator[tuple[str, Any]]:
        start, end, usize, crc = _CHUNK_HDR.unpack_from(body, 0)
        (clen,) = _U32.unpack_from(body, 28)
        compression = body[32:32 + clen].decode("utf-8")
        pos = 32 + clen
        (dlen,) = _U64.unpack_from(body, pos)
        data = body[pos + 8:pos + 8 + dlen]
        if len(data) != dlen:
            raise ValueError("chunk data cut short")
        if compression == "zstd":
            raw = self._dctx.decompress(data, max_output_size=usize)
        elif compression == "lz4":
            if _lz4 is None:
                raise ValueError("lz4 chunk but the lz4 package is not installed")
            raw = _lz4.decompress(data)
        elif compression == "":
            raw = data
        else:
            raise ValueError(f"unknown chunk compression {compression!r}")
        if len(raw) != usize:
            raise ValueError(f"chunk decompressed to {len(raw)} bytes, expected {usize}")
        if self.validate_crc and crc and zlib.crc32(raw) != crc:
            raise ValueError("chunk CRC mismatch")
        # Parse everything first so a bad chunk yields nothing rather than half of itself.
        out = []
        view = memoryview(raw)
        p, n = 0, len(raw)
        while p < n:
            if p + 9 > n:
                raise ValueError("record header cut inside chunk")
            op, length = _REC.unpack_from(raw, p)
            b = p + 9
            if b + length > n:
                raise ValueError("record cut inside chunk")
            if op == Opcode.MESSAGE:
                r = self._message(view, b, length)
            elif op == Opcode.CHANNEL:
                r = self._on_channel(bytes(view[b:b + length]))
            elif op == Opcode.SCHEMA:
                r = self._on_schema(bytes(view[b:b + length]))
            else:
                r = None
            if r is not None:
                out.append(r)
            p = b + length
        return iter(out)

    def records(self) -> Iterator[tuple[str, Any]]:
        try:
            fh: BinaryIO = open(self.path, "rb")
        except OSError as e:
            raise CaptureError(f"{self.path}: {e.strerror or e}") from None
        with fh:
            if fh.read(8) != MAGIC:
                raise CaptureError(f"{self.path}: not an MCAP file (bad magic)")
            offset = 8
            while True:
                head = fh.read(9)
                if len(head) == 0:
                    self._cut(offset, "file ends without a footer")
                    return
                if len(head) < 9:
                    self._cut(offset, "record header cut short")
                    return
                op, length = _REC.unpack(head)
                if length > (1 << 34):
                    self._cut(offset, f"record length {length} is not plausible")
                    return
                body = fh.read(length)
                if len(body) < length:
                    self._cut(offset, f"record (opcode 0x{op:02x}) cut short: {len(body)} of {length} bytes")
                    return
                here = offset
                offset += 9 + length
                if op == Opcode.CHUNK:
                    try:
                        yield from self._chunk_records(body)
                    except (ValueError, zstandard.ZstdError, struct.error, UnicodeDecodeError) as e:
                        self.corrupt_chunks += 1
                        self.error = f"{self.path}: corrupt chunk at byte {here}: {e}"
                    continue
                if op == Opcode.MESSAGE:
                    r = self._message(memoryview(body), 0, length)
                elif op == Opcode.CHANNEL:
                    r = self._on_channel(body)
                elif op == Opcode.SCHEMA:
                    r = self._on_schema(body)
                elif op == Opcode.ATTACHMENT:
                    r = ("attachment", Attachment.read(ReadDataStream(BytesIO(body))))
                elif op == Opcode.METADATA:
                    r = ("metadata", Metadata.read(ReadDataStream(BytesIO(body))))
                elif op == Opcode.HEADER:
                    r = ("header", Header.read(ReadDataStream(BytesIO(body))))
                elif op in (Opcode.DATA_END, Opcode.FOOTER):
                    self.complete = True
                    return
                else:  # message indexes and anything unknown
                    r = None
                if r is not None:
                    yield r

    def _cut(self, offset: int, what: str) -> None:
        self.truncated = True
        self.error = f"{self.path}: truncated at byte {offset}: {what} (after {self.messages} messages)"

    def __iter__(self) -> Iterator[RawMessage]:
        for kind, r in self.records():
            if kind == "message":
                yield r


def _report(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def iter_raw(
    path: str | Path,
    topics: Callable[[str], bool] | Iterable[str] | None = None,
    stats: CaptureStats | None = None,
    report: Callable[[str], None] | None = _report,
    validate_crc: bool = False,
    expand: bool = True,
) -> Iterator[RawMessage]:
    """Every message of a file or capture folder, payload bytes as they crossed the bus.

    A message recorded compact (`[recorder] compact = true`, io/scan_layout.py) is
    handed out as the payload it was made from, byte for byte; `expand=False` gives the
    records as stored in the file."""
    stats = stats if stats is not None else CaptureStats()
    want = _topic_filter(topics)
    compact = scan_layout.SCHEMA_KINDS
    for f in capture_files(path):
        rd = CaptureReader(f, validate_crc=validate_crc)
        stats.files += 1
        for m in rd:
            if want is None or want(m.channel.topic):
                stats.messages += 1
                if expand and m.channel.schema_name in compact:
                    data = scan_layout.expand_payload(m.data)
                    if data is not m.data:
                        m = RawMessage(m.channel, m.log_time, m.publish_time, m.sequence, data)
                yield m
        stats.corrupt_chunks += rd.corrupt_chunks
        if rd.truncated or rd.corrupt_chunks:
            line = rd.error or f"{f}: damaged"
            if rd.truncated:
                line += " — `peopleflow recover` rewrites it as a valid indexed file"
            stats.truncated.append(line)
            if report:
                report(line)


def _topic_filter(topics) -> Callable[[str], bool] | None:
    if topics is None:
        return None
    if callable(topics):
        return topics
    wanted = set(topics)
    return wanted.__contains__


def read_capture(
    path: str | Path,
    topics: Callable[[str], bool] | Iterable[str] | None = None,
    kinds: Iterable[str] | None = None,
    check: bool = False,
    stats: CaptureStats | None = None,
    report: Callable[[str], None] | None = _report,
) -> Iterator[tuple[str, dict[str, Any], int]]:
    """(topic, decoded message, log_time_ns) for every msgpack message of a file or capture folder.

    Foxglove mirror channels (JSON) are left out. A message recorded compact
    comes back as the message it was made from (float32 `ranges` of a scan, the
    `tracks` of a tracks message, bit for bit: io/scan_layout.py). `kinds` keeps only
    those message kinds; `check=True`
    validates each message against its schema. A message that does not decode
    is counted in stats.bad and reported once per topic, and reading goes on.
    """
    stats = stats if stats is not None else CaptureStats()
    want_kinds = set(kinds) if kinds is not None else None
    reported: set[str] = set()
    kind_of, coded = scan_layout.SCHEMA_KINDS, scan_layout.CODED
    for m in iter_raw(path, topics, stats, report, expand=False):
        ch = m.channel
        if ch.message_encoding != MESSAGE_ENCODING:
            continue
        if want_kinds is not None and ch.schema_name and kind_of.get(ch.schema_name, ch.schema_name) not in want_kinds:
            continue  # cheap skip by channel schema, no decode
        try:
            msg = messages.decode(m.data, check=False)
            if not isinstance(msg, dict):
                raise messages.MessageError("not a map")
            if msg.get("kind") in coded:
                msg = scan_layout.expand_record(msg)
            if check:
                messages.validate(msg)
        except messages.MessageError as e:
            stats.bad += 1
            if ch.topic not in reported:
                reported.add(ch.topic)
                line = f"{ch.topic}: message at log time {m.log_time} does not decode: {e}"
                stats.problems.append(line)
                if report:
                    report(line)
            continue
        if want_kinds is not None and msg.get("kind") not in want_kinds:
            continue
        yield ch.topic, msg, m.log_time


def read_sensor_scans(
    path: str | Path,
    sensor_id: str,
    stats: CaptureStats | None = None,
    report: Callable[[str], None] | None = _report,
) -> Iterator[Scan | Odom]:
    """The scans (and odometry) of one sensor from a capture, as records for a replayer.

    Scans come from the channel whose topic ends in `/<sensor_id>/scan` (the
    contract's capture.mcap rule), odometry from `/<sensor_id>/odom`, in
    recording order; `Scan.line` is the 1-based index of the message in that
    sensor's scan channel (for reports). Compact scans come back bit for bit
    as they were published (read_capture).
    """
    import numpy as np

    scan_suffix, odom_suffix = f"/{sensor_id}/scan", f"/{sensor_id}/odom"

    def wanted(topic: str) -> bool:
        return topic.endswith(scan_suffix) or topic.endswith(odom_suffix)

    n = 0
    for topic, msg, _log in read_capture(path, topics=wanted, stats=stats, report=report):
        kind = msg.get("kind")
        try:
            if kind == "scan":
                n += 1
                inten = msg.get("intensities")
                yield Scan(
                    stamp_ns=int(msg["stamp_ns"]),
                    angle_min=float(msg["angle_min"]),
                    angle_increment=float(msg["angle_increment"]),
                    ranges=np.frombuffer(msg["ranges"], dtype="<f4").astype(np.float32),
                    range_max=float(msg.get("range_max", float("nan"))),
                    range_min=float(msg.get("range_min", 0.0)),
                    intensities=np.frombuffer(inten, dtype="<f4").astype(np.float32) if inten else None,
                    line=n,
                )
            elif kind == "odometry":
                yield Odom(
                    stamp_ns=int(msg["stamp_ns"]), x=float(msg["x"]), y=float(msg["y"]), yaw=float(msg["yaw"]),
                    vx=float(msg.get("vx", 0.0)), wz=float(msg.get("wz", 0.0)),
                    frame=str(msg.get("frame", "odom")), child_frame=str(msg.get("child_frame", "base_link")),
                )
        except (KeyError, TypeError, ValueError) as e:
            if stats is not None:
                stats.bad += 1
            if report:
                report(f"{path}: {topic}: message {n}: {type(e).__name__}: {e}")
