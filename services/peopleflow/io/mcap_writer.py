"""Capture writer: everything that crossed the bus into closed, indexed MCAP files.

`CaptureWriter` writes one channel per bus key (topic = the full zenoh key,
e.g. `pf/hall/sensor/sick/scan`), message encoding `msgpack`, schema = the JSON
Schema text of `schemas/<kind>.json` (encoding `jsonschema`). Payloads are
written byte for byte as they were received: nothing is re-encoded.

Files are chunked and zstd-compressed, the current chunk is closed and handed
to the OS at least every `flush_s` seconds (so a SIGKILL loses at most that
interval; `peopleflow recover` rewrites the cut file), and the capture rotates
by size and by time into a folder of closed, indexed files:

    capture.mcap, capture-0001.mcap, capture-0002.mcap, ...

The first file keeps the contract's name `capture.mcap`; `capture_files()` in
`io/capture.py` lists a folder in recording order. Retention deletes the oldest
files first, never the one being written: beyond `retention_files` files,
older than `retention_days`, or beyond `retention_gb` in all.

A restarted recorder resumes from a checkpoint (`position` after a flush):
`roll_back` cuts the set back to exactly it and the file a kill left without a
summary is closed where it stands (recover.close_in_place), so the set stays
valid and indexed and what is recorded again after the checkpoint is there once.

Records: schema and channel records are written to the data section outside
chunks, right when a channel first appears, so a file cut inside a chunk still
names every channel of the chunks before it. Log time is the recorder's receive
time (wall clock, never decreasing within a file: stamps of replayed logs are
years old and each sensor has its own clock); publish time is the message's own
`stamp_ns`.

The message path is hand-written (one struct.pack and two bytearray appends per
message) because mcap's `Writer.add_message` costs ~12 us a message, which is
most of the recorder's budget at 5,000 scans/s; every other record is built with
the `mcap` package's record classes, and files read back with its readers
(mcap's make_reader / StreamReader, CRCs validated, in the tests). Full chunks
are compressed and written by one worker thread (zstd releases the GIL), so
the bus loop goes on while the previous chunk is compressed.

Size rotation counts compressed bytes: the file plus what is still queued or in
memory at the compression ratio seen so far, so files come out at about
`rotate_mb` (plus at most one chunk).
"""

from __future__ import annotations

import contextlib
import os
import re
import struct
import sys
import time
import zlib
from array import array
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC

from .. import messages

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
PROFILE = ""  # no well-known profile fits msgpack + jsonschema
LIBRARY = "peopleflow-recorder"
BASE_NAME = "capture"

_MSG_HDR = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_MSG_FIXED = 2 + 4 + 8 + 8
_IDX_HDR = struct.Struct("<BQHI")  # opcode, record length, channel, records length
_LITTLE = sys.byteorder == "little"
SIZE_CHECK_BYTES = 64 * 1024
RETENTION_CHECK_S = 60.0  # retention by age and size between rotations


@dataclass(frozen=True)
class ChannelSpec:
    """What a channel is, independent of any one file (ids are per file)."""

    topic: str
    message_encoding: str = MESSAGE_ENCODING
    schema_name: str = ""  # "" = no schema
    schema_encoding: str = ""
    schema_data: bytes = b""
    metadata: tuple[tuple[str, str], ...] = ()


def bus_channel(topic: str, kind: str | None) -> ChannelSpec:
    """The channel of a bus key carrying messages of `kind` (None or unknown: schemaless msgpack)."""
    if kind is not None:
        try:
            sch = messages.schema(kind)
        except messages.MessageError:
            sch = None
        if sch is not None:
            return ChannelSpec(topic, MESSAGE_ENCODING, kind, SCHEMA_ENCODING, sch.text.encode("utf-8"))
    return ChannelSpec(topic, MESSAGE_ENCODING)


class McapFile:
    """One MCAP file being written: chunked, zstd, fully indexed and summarised on close().

    With `threaded=True` a full chunk is compressed and written by one worker
    thread (zstd, crc32 and the file write release the GIL, so this uses the
    second core) while messages go on filling the next chunk. Every record
    write goes through that one worker, in order; at most MAX_PENDING chunks
    wait for it (then add_message blocks: back-pressure, flat memory).
    `flush()` and `close()` wait until everything is written.
    """

    MAX_PENDING = 4

    def __init__(
        self,
        path: Path,
        chunk_size: int = 1 << 20,
        compression_level: int = 3,
        library: str = LIBRARY,
        threaded: bool = False,
        ratio_hint: float = 1.0,
    ):
        self.path = Path(path)
        self._ratio_hint = ratio_hint  # compression ratio assumed until this file has written a chunk
        self._fh = open(self.path, "wb", buffering=0)  # every write goes straight to the OS
        self._pos = 0  # bytes written (worker side)
        # Chunks handed to the worker and not yet written count with their raw size (one writer
        # thread per counter, so no lock is needed).
        self._raw_submitted = 0  # main thread
        self._raw_done = 0  # worker
        self._comp_done = 0  # worker: compressed bytes of those chunks
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=compression_level)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-writer") if threaded else None
        self._jobs: deque[Future] = deque()
        self._chunk = bytearray()
        self._chunk_start = 0
        self._chunk_end = 0
        self._index: dict[int, array] = {}  # channel id -> interleaved (log_time, offset)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []  # worker side
        self._attachment_indexes: list[AttachmentIndex] = []  # worker side
        self._metadata_indexes: list[MetadataIndex] = []  # worker side
        self._counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time = 0
        self.closed = False
        rb = RecordBuilder()
        Header(profile=PROFILE, library=library).write(rb)
        head = MCAP0_MAGIC + rb.end()
        self._submit(self._write, head)

    # --- low level ---

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data)
        while view:
            n = self._fh.write(view)
            if n is None:  # only for non-blocking files; ours blocks
                continue
            view = view[n:]
        self._pos += len(data)

    def _submit(self, fn: Callable[..., None], *args: object) -> None:
        if self._pool is None:
            fn(*args)
            return
        jobs = self._jobs
        while jobs and jobs[0].done():
            jobs.popleft().result()  # re-raises a worker error (disk full) here
        jobs.append(self._pool.submit(fn, *args))
        while len(jobs) > self.MAX_PENDING:
            jobs.popleft().result()

    def _wait(self) -> None:
        while self._jobs:
            self._jobs.popleft().result()

    @property
    def size(self) -> int:
        """About the file's size: bytes written, plus chunks queued or in memory at the compression ratio so far."""
        raw_done = self._raw_done
        return self._pos + int((self._raw_submitted - raw_done + len(self._chunk)) * self.ratio)

    @property
    def ratio(self) -> float:
        """Compressed / raw size of the chunks written so far (the hint before the first)."""
        raw, comp = self._raw_done, self._comp_done
        return comp / raw if raw else self._ratio_hint

    # --- records ---

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        sch = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas.append(sch)
        rb = RecordBuilder()
        sch.write(rb)
        rec = rb.end()
        self._submit(self._write, rec)
        return sid

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError(f"{self.path}: more than 65535 channels")
        ch = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(ch)
        rb = RecordBuilder()
        ch.write(rb)
        rec = rb.end()
        self._submit(self._write, rec)
        return cid

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int = 0) -> None:
        chunk = self._chunk
        if not chunk:
            self._chunk_start = log_time
            self._chunk_end = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = array("Q")
        idx.append(log_time)
        idx.append(len(chunk))
        chunk += _MSG_HDR.pack(Opcode.MESSAGE, _MSG_FIXED + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time)
        chunk += data
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self.message_count += 1
        if self.start_time is None or log_time < self.start_time:
            self.start_time = log_time
        if log_time > self.end_time:
            self.end_time = log_time
        if len(chunk) >= self._chunk_size:
            self.close_chunk()

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0, create_time: int = 0) -> None:
        self.close_chunk()
        att = Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data)
        rb = RecordBuilder()
        att.write(rb)
        rec = rb.end()

        def job() -> None:
            self._attachment_indexes.append(AttachmentIndex(
                offset=self._pos, length=len(rec), create_time=create_time, log_time=log_time,
                data_size=len(data), name=name, media_type=media_type,
            ))
            self._write(rec)

        self._submit(job)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.close_chunk()
        rb = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(rb)
        rec = rb.end()

        def job() -> None:
            self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec), name=name))
            self._write(rec)

        self._submit(job)

    def close_chunk(self) -> None:
        """Hand the chunk in memory over to be compressed and written with its message indexes."""
        if not self._chunk:
            return
        raw, index = self._chunk, self._index
        self._chunk, self._index = bytearray(), {}
        self._raw_submitted += len(raw)
        self._submit(self._write_chunk, raw, index, self._chunk_start, self._chunk_end)

    def _write_chunk(self, raw: bytearray, index: dict[int, array], start: int, end: int) -> None:
        comp = self._zstd.compress(raw)
        chunk = Chunk(
            compression="zstd", data=comp, message_start_time=start, message_end_time=end,
            uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw),
        )
        rb = RecordBuilder()
        chunk.write(rb)
        chunk_rec = rb.end()
        chunk_offset = self._pos
        out = [chunk_rec]
        offsets: dict[int, int] = {}
        pos = chunk_offset + len(chunk_rec)
        for cid, idx in index.items():
            if not _LITTLE:
                idx.byteswap()
            body = idx.tobytes()
            rec = _IDX_HDR.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body)) + body
            offsets[cid] = pos
            pos += len(rec)
            out.append(rec)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end,
            chunk_start_offset=chunk_offset, chunk_length=len(chunk_rec),
            message_index_offsets=offsets, message_index_length=pos - chunk_offset - len(chunk_rec),
            compression="zstd", compressed_size=len(comp), uncompressed_size=len(raw),
        ))
        self._write(b"".join(out))
        self._comp_done += len(comp)
        self._raw_done += len(raw)

    def flush(self, fsync: bool = False) -> None:
        """Close the current chunk and wait until it is written: it then survives a kill of this process."""
        self.close_chunk()
        self._wait()
        if fsync:
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        """Write the summary (schemas, channels, statistics, indexes), footer and magic."""
        if self.closed:
            return
        self.close_chunk()
        self._wait()
        if self._pool is not None:
            self._pool.shutdown()
        stats = Statistics(
            message_count=self.message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self.start_time or 0,
            message_end_time=self.end_time,
            channel_message_counts=dict(self._counts),
        )
        self._write(summary_tail(self._pos, self._schemas, self._channels, stats, self._chunk_indexes,
                                 self._attachment_indexes, self._metadata_indexes))
        self._fh.close()
        self.closed = True

    @property
    def written(self) -> int:
        """Bytes in the OS file; exact right after flush() (nothing queued then)."""
        return self._pos

    def discard(self) -> None:
        """After a write failed (disk full): let queued writes finish or fail, close the OS file,
        report nothing. What is in the file past the last flush is then undefined (a chunk may be
        half written); the caller cuts it back to a flush point (`roll_back`)."""
        if self.closed:
            return
        self._chunk, self._index = bytearray(), {}
        while self._jobs:
            try:
                self._jobs.popleft().result()
            except OSError:
                pass
        if self._pool is not None:
            self._pool.shutdown()
        try:
            self._fh.close()
        except OSError:
            pass
        self.closed = True

    def abandon(self) -> None:
        """Close the OS file without a summary, as a crash would (tests); queued writes are finished first."""
        try:
            self._wait()
        finally:
            if self._pool is not None:
                self._pool.shutdown()
            self._fh.close()
            self.closed = True


def summary_tail(data_end: int, schemas: list[Schema], channels: list[Channel], stats: Statistics,
                 chunk_indexes: list[ChunkIndex], attachment_indexes: list[AttachmentIndex],
                 metadata_indexes: list[MetadataIndex]) -> bytes:
    """What closes a file whose data section ends at byte `data_end`: data end record, summary
    (schemas, channels, statistics, indexes, summary offsets), footer and magic. Shared by
    McapFile.close and recover.close_in_place, which closes a cut file where it stands."""
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    head = rb.end()
    summary_start = data_end + len(head)
    sb = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: Opcode, records: list) -> None:
        if not records:
            return
        start = sb.count
        for r in records:
            r.write(sb)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=sb.count - start))

    group(Opcode.SCHEMA, schemas)
    group(Opcode.CHANNEL, channels)
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(Opcode.ATTACHMENT_INDEX, attachment_indexes)
    group(Opcode.METADATA_INDEX, metadata_indexes)
    summary_offset_start = summary_start + sb.count
    for o in offsets:
        o.write(sb)
    summary = sb.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
    fb = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(fb)
    return head + summary + fb.end() + MCAP0_MAGIC


# --- file names of a capture set ---

_NAME = re.compile(r"^(?P<base>.+?)(?:-(?P<n>\d{4,}))?\.mcap$")


def capture_name(base: str, index: int) -> str:
    return f"{base}.mcap" if index == 0 else f"{base}-{index:04d}.mcap"


def capture_index(path: Path, base: str = BASE_NAME) -> int | None:
    """Position of a file in its capture set (capture.mcap = 0, capture-0007.mcap = 7), None if foreign."""
    m = _NAME.match(Path(path).name)
    if not m or m.group("base") != base:
        return None
    return int(m.group("n")) if m.group("n") else 0


def capture_set(folder: Path, base: str = BASE_NAME) -> list[Path]:
    """The files of a capture in a folder, in recording order."""
    found = []
    if Path(folder).is_dir():
        for p in Path(folder).iterdir():
            i = capture_index(p, base)
            if i is not None and p.is_file():
                found.append((i, p))
    return [p for _, p in sorted(found)]


def _is_indexed(path: Path) -> bool:
    from .recover import is_indexed  # recover builds on this module

    return is_indexed(path)


def _close_in_place(path: Path) -> bool:
    """Close a file cut by a kill where it stands; False when it held nothing and was removed."""
    from .recover import close_in_place

    if close_in_place(path).empty:
        path.unlink(missing_ok=True)  # created and killed before its header was written
        return False
    return True


def roll_back(folder: str | Path, at: tuple[str, int], base: str = BASE_NAME) -> tuple[list[Path], Path | None]:
    """Cut a capture set back to a checkpoint `at` = (file name, bytes) (CaptureWriter.position
    after a flush): files begun after that file are removed (returned), that file is cut to that
    length (a record boundary: the flush wrote whole chunks) and closed where it stands.

    What the set then holds is exactly what the checkpoint describes, which is what lets a
    restarted recorder record again, once, what came after it. Idempotent. A file the
    checkpoint names that is gone (retention) leaves only the removal of later ones to do.
    Returns the files removed and the file closed where it stands (None: it was whole)."""
    folder = Path(folder)
    name, length = at
    idx = capture_index(folder / name, base)
    if idx is None:
        return [], None
    removed = []
    for p in capture_set(folder, base):
        i = capture_index(p, base)
        if i is not None and i > idx:
            p.unlink(missing_ok=True)  # opened after the checkpoint: holds nothing it counts
            removed.append(p)
    path = folder / name
    closed = None
    if path.is_file():
        if path.stat().st_size > length:
            os.truncate(path, length)
        if not _is_indexed(path):
            closed = path if _close_in_place(path) else None
    return removed, closed


@dataclass
class WriterStats:
    messages: int = 0
    bytes_in: int = 0
    files: int = 0
    flushes: int = 0
    removed: list[Path] = field(default_factory=list)  # deleted by retention
    moved: list[Path] = field(default_factory=list)  # an earlier capture moved aside on start
    discarded: list[Path] = field(default_factory=list)  # begun after the checkpoint resumed from (resume_at)
    closed_cut: list[Path] = field(default_factory=list)  # files cut by a kill, closed on resume


class CaptureWriter:
    """A rotating MCAP capture in one folder.

    `write(topic, payload, log_time_ns, publish_time_ns, spec)` appends one
    message; the channel is declared in each file on first use from `spec`
    (remembered per topic, so later calls may omit it). Call `tick()` often
    (the recorder does after every batch): it flushes when `flush_s` has
    passed. Rotation happens before a message that would go to a file already
    `rotate_mb` large or `rotate_s` old (by log time); `on_new_file(writer)` is
    called after each new file is opened (the Foxglove mirror re-sends its
    transforms there so each file stands alone).

    `resume=False` starts a new capture: files of an earlier capture with the
    same base name in the folder are moved into a subfolder
    `<base>-earlier-<time of its last file>/` (reported in stats.moved), never deleted.
    `resume=True` (a restarted recorder) keeps them and continues numbering
    in a new file; with `resume_at=(file name, bytes)`, the `position` of a
    checkpoint, the set is first cut back to exactly that point (`roll_back`:
    files begun after it removed, that file cut to that length), so a
    restarted recorder that records again what came after the checkpoint
    holds it once. Files of the set left without a summary by a kill are
    closed where they stand (recover.close_in_place), so the set stays indexed.
    `flush()` returns once the data is written to the OS (`fsync=True` also
    syncs it to disk, for power loss, at some cost every flush).

    Retention, applied at each new file and every RETENTION_CHECK_S: at most
    `retention_files` files, none older than `retention_days` (by its last
    write, against `wall_clock`), at most `retention_gb` in all (the file
    being written counts, and is never deleted); oldest first, 0 = no limit.
    `clock` times the flushes (monotonic: a step of the wall clock must not
    stop them); `wall_clock` ages files, as their modification times do.
    """

    def __init__(
        self,
        folder: str | Path,
        base: str = BASE_NAME,
        *,
        flush_s: float = 1.0,
        rotate_mb: float = 1024.0,
        rotate_s: float = 3600.0,
        retention_files: int = 0,
        retention_days: float = 0.0,
        retention_gb: float = 0.0,
        chunk_size: int = 1 << 20,
        compression_level: int = 3,
        resume: bool = False,
        resume_at: tuple[str, int] | None = None,
        fsync: bool = False,
        metadata: dict[str, str] | None = None,
        attachments: list[tuple[str, str, bytes]] | None = None,
        on_new_file: Callable[[CaptureWriter], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        threaded: bool = True,
    ):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.base = base
        self.flush_s = float(flush_s)
        self.rotate_bytes = int(rotate_mb * 1e6) if rotate_mb and rotate_mb > 0 else 0
        self.rotate_ns = int(rotate_s * 1e9) if rotate_s and rotate_s > 0 else 0
        self.retention_files = int(retention_files)
        self.retention_s = float(retention_days) * 86400.0 if retention_days and retention_days > 0 else 0.0
        self.retention_bytes = int(retention_gb * 1e9) if retention_gb and retention_gb > 0 else 0
        self._wall_clock = wall_clock
        self.chunk_size = int(chunk_size)
        self.compression_level = int(compression_level)
        self.fsync = fsync
        self.metadata = dict(metadata or {})
        self.attachments = list(attachments or [])
        self.on_new_file = on_new_file
        self._clock = clock
        self.threaded = threaded
        self.stats = WriterStats()
        self._specs: dict[str, ChannelSpec] = {}
        self._ids: dict[str, int] = {}  # topic -> channel id in the current file
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._file: McapFile | None = None
        self._file_first_log: int | None = None
        self._last_log = 0
        self._unchecked = 0  # input bytes since the last look at the file size
        self._last_flush = clock()
        self._last_retention = self._last_flush
        self.files: list[Path] = []  # every file this writer created, in order (some may be deleted by retention)

        if resume:
            if resume_at is not None:
                removed, closed = roll_back(self.folder, resume_at, base)
                self.stats.discarded += removed
                if closed is not None:
                    self.stats.closed_cut.append(closed)
            for p in capture_set(self.folder, base):
                if not _is_indexed(p):
                    try:
                        if _close_in_place(p):
                            self.stats.closed_cut.append(p)
                    except ValueError:  # not an MCAP file (CaptureError): not ours to touch
                        pass
            existing = capture_set(self.folder, base)
            self._next_index = (capture_index(existing[-1], base) + 1) if existing else 0
        else:
            existing = capture_set(self.folder, base)
            if existing:
                # Never delete a capture on start: move it aside (a restart that was not flagged
                # as one must not cost the data so far); `peopleflow export` can still read it.
                stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(existing[-1].stat().st_mtime))
                aside = self.folder / f"{base}-earlier-{stamp}"
                n = 1
                while aside.exists():
                    n += 1
                    aside = self.folder / f"{base}-earlier-{stamp}-{n}"
                aside.mkdir()
                for p in existing:
                    p.rename(aside / p.name)
                    self.stats.moved.append(aside / p.name)
            self._next_index = 0
        self._open()

    # --- files ---

    @property
    def path(self) -> Path:
        assert self._file is not None
        return self._file.path

    @property
    def position(self) -> tuple[str, int]:
        """(file name, bytes) of the current file: after flush(), a point `resume_at` can cut back to."""
        assert self._file is not None
        return self._file.path.name, self._file.written

    def _open(self) -> None:
        path = self.folder / capture_name(self.base, self._next_index)
        self._next_index += 1
        hint = self._file.ratio if self._file is not None else 1.0
        self._file = McapFile(path, self.chunk_size, self.compression_level, threaded=self.threaded, ratio_hint=hint)
        self._ids = {}
        self._schema_ids = {}
        self._file_first_log = None
        self.files.append(path)
        self.stats.files += 1
        meta = {"file_index": str(self._next_index - 1), "opened_ns": str(time.time_ns()), **self.metadata}
        self._file.add_metadata("peopleflow", meta)
        for name, media_type, data in self.attachments:
            self._file.add_attachment(name, media_type, data, log_time=time.time_ns(), create_time=time.time_ns())
        self._enforce_retention()
        if self.on_new_file is not None:
            self.on_new_file(self)

    def _enforce_retention(self) -> None:
        if not (self.retention_files > 0 or self.retention_s > 0 or self.retention_bytes > 0):
            return
        self._last_retention = self._clock()
        current = self._file.path if self._file else None
        files = capture_set(self.folder, self.base)  # oldest first
        sizes: dict[Path, int] = {}
        mtimes: dict[Path, float] = {}
        for p in files:
            try:
                st = p.stat()
            except FileNotFoundError:  # removed from under us: not ours to count
                continue
            sizes[p], mtimes[p] = st.st_size, st.st_mtime
        if current is not None and self._file is not None:
            sizes[current] = max(sizes.get(current, 0), self._file.size)
        files = [p for p in files if p in sizes]
        doomed: list[Path] = []
        if self.retention_files > 0:
            doomed += files[: max(0, len(files) - self.retention_files)]
        if self.retention_s > 0:
            limit = self._wall_clock() - self.retention_s
            for p in files:  # the oldest run of old files: a file written since stops it (no holes)
                if mtimes[p] >= limit:
                    break
                doomed.append(p)
        if self.retention_bytes > 0:
            total = sum(sizes[p] for p in files if p not in doomed)
            for p in files:  # the oldest go first until the rest fits
                if total <= self.retention_bytes:
                    break
                if p not in doomed and p != current:
                    doomed.append(p)
                    total -= sizes[p]
        for p in files:  # in recording order, so a reader never sees a hole in the middle
            if p in doomed and p != current:
                p.unlink(missing_ok=True)
                self.stats.removed.append(p)

    def rotate(self) -> None:
        """Close the current file (summary, indexes) and continue in the next one."""
        assert self._file is not None
        self._file.close()
        # its age for retention: the last write on the writer's clock (the file system's own
        # mtime, except in a soak, where data time runs faster)
        t = int(self._wall_clock() * 1e9)
        with contextlib.suppress(OSError):
            os.utime(self._file.path, ns=(t, t))
        self._open()

    # --- channels and messages ---

    def define(self, spec: ChannelSpec) -> None:
        """Remember a channel (declared in each file when its first message comes)."""
        self._specs[spec.topic] = spec

    def known(self, topic: str) -> bool:
        return topic in self._specs

    def _declare(self, topic: str) -> int:
        spec = self._specs[topic]
        assert self._file is not None
        sid = 0
        if spec.schema_name:
            skey = (spec.schema_name, spec.schema_encoding, spec.schema_data)
            sid = self._schema_ids.get(skey, 0)
            if not sid:
                sid = self._schema_ids[skey] = self._file.add_schema(*skey)
        cid = self._file.add_channel(topic, spec.message_encoding, sid, dict(spec.metadata))
        self._ids[topic] = cid
        return cid

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int = 0,
              spec: ChannelSpec | None = None, sequence: int = 0) -> None:
        """Append one message. Log times that go backwards are clamped (files stay ordered)."""
        if log_time_ns < self._last_log:
            log_time_ns = self._last_log
        self._last_log = log_time_ns
        f = self._file
        assert f is not None
        if self._file_first_log is None:
            self._file_first_log = log_time_ns
        elif (self.rotate_ns and log_time_ns - self._file_first_log >= self.rotate_ns) or (
            # the size estimate is cheap but not free: look at it every SIZE_CHECK_BYTES of input
            self.rotate_bytes and self._unchecked >= SIZE_CHECK_BYTES and self._size_due(f)
        ):
            self.rotate()
            f = self._file
            if self._file_first_log is None:
                self._file_first_log = log_time_ns
        cid = self._ids.get(topic)
        if cid is None:
            if spec is not None:
                self._specs[topic] = spec
            elif topic not in self._specs:
                self._specs[topic] = ChannelSpec(topic)
            cid = self._declare(topic)
        f.add_message(cid, log_time_ns, publish_time_ns if publish_time_ns > 0 else 0, data, sequence)
        n = len(data)
        self._unchecked += n
        self.stats.messages += 1
        self.stats.bytes_in += n

    def _size_due(self, f: McapFile) -> bool:
        self._unchecked = 0
        return f.size >= self.rotate_bytes

    def tick(self, now: float | None = None) -> bool:
        """Flush if `flush_s` has passed since the last flush; True if it flushed. Retention by
        age and size also runs here now and then: a capture that never rotates (a quiet site)
        still ages, and the file being written still grows."""
        now = self._clock() if now is None else now
        if (self.retention_s or self.retention_bytes) and now - self._last_retention >= RETENTION_CHECK_S:
            self._enforce_retention()
            self._last_retention = now
        if now - self._last_flush >= self.flush_s:
            self.flush(now)
            return True
        return False

    def flush(self, now: float | None = None) -> None:
        assert self._file is not None
        self._file.flush(fsync=self.fsync)
        self._last_flush = self._clock() if now is None else now
        self.stats.flushes += 1

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()

    def abandon(self) -> None:
        """Stop without writing a summary, as a crash would (for tests)."""
        if self._file is not None and not self._file.closed:
            self._file.abandon()

    def discard(self) -> None:
        """Stop after a write failed (disk full): nothing more is written, not even a summary.
        The caller cuts the set back to its last checkpoint (`roll_back`)."""
        if self._file is not None:
            self._file.discard()

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
