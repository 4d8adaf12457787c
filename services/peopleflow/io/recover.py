"""Turn a truncated or damaged MCAP capture into a valid, indexed one.

The mcap library reads only files with a summary, so a capture cut by a kill
or a power loss is stream-read here record by record (io/capture.py's tolerant
reader: everything before the first damaged record, skipping complete but
corrupt chunks) and rewritten with io/mcap_writer.McapFile: chunked, zstd,
message indexes, chunk indexes, statistics, summary and footer. Schemas,
channels (topics, encodings, metadata), log / publish times, sequence numbers,
attachments and metadata records are kept as they were.

`close_in_place` is the cheap way for the recorder's own files cut by a kill or
cut back to a checkpoint (services/recorder.py): it reads only the record
headers (chunk bodies are skipped, the last one is checked), cuts the file after
its last complete chunk and appends the summary, so it costs a few reads and no
space (a rewrite needs as much free space again as the file, which a full disk
does not have).
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from .capture import MAGIC, CaptureError, CaptureReader
from .mcap_writer import McapFile, summary_tail

_FOOTER_LEN = 9 + 20  # opcode + length + summary_start + summary_offset_start + crc


@dataclass
class RecoverResult:
    source: Path
    out: Path | None
    messages: int = 0
    channels: int = 0
    schemas: int = 0
    attachments: int = 0
    metadata: int = 0
    truncated: bool = False
    corrupt_chunks: int = 0
    error: str | None = None  # where the source was damaged
    last_log_time: int = 0
    empty: bool = False  # close_in_place: cut before its header was whole; it holds nothing (left as is)


def is_indexed(path: str | Path) -> bool:
    """True if the file ends with a footer and a summary the mcap library can read."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size < 8 + _FOOTER_LEN + 8:
            return False
        with open(p, "rb") as fh:
            fh.seek(size - 8 - _FOOTER_LEN)
            tail = fh.read(_FOOTER_LEN + 8)
            if tail[-8:] != MAGIC or tail[0] != 0x02:
                return False
            (summary_start,) = struct.unpack_from("<Q", tail, 9)
            if summary_start == 0 or summary_start >= size:
                return False
            fh.seek(0)
            summary = make_reader(fh).get_summary()
            return summary is not None and summary.statistics is not None
    except Exception:  # any parse error means: not a valid indexed file
        return False


def recover(source: str | Path, out: str | Path, chunk_size: int = 1 << 20, compression_level: int = 3) -> RecoverResult:
    """Rewrite `source` (maybe cut short) into `out`, a valid indexed MCAP file."""
    src, dst = Path(source), Path(out)
    if src.resolve() == dst.resolve():
        raise ValueError(f"{src}: recover needs an output other than its input")
    res = RecoverResult(src, dst)
    rd = CaptureReader(src, validate_crc=True)
    w = McapFile(dst, chunk_size=chunk_size, compression_level=compression_level, library="peopleflow-recover")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    try:
        for kind, r in rd.records():
            if kind == "schema":
                schema_ids[r.id] = w.add_schema(r.name, r.encoding, bytes(r.data))
                res.schemas += 1
            elif kind == "channel":
                sid = schema_ids.get(r.schema_id, 0)
                channel_ids[r.id] = w.add_channel(r.topic, r.message_encoding, sid, r.metadata)
                res.channels += 1
            elif kind == "message":
                cid = channel_ids.get(r.channel.id)
                if cid is None:
                    continue
                w.add_message(cid, r.log_time, r.publish_time, r.data, r.sequence)
                res.messages += 1
                res.last_log_time = max(res.last_log_time, r.log_time)
            elif kind == "attachment":
                w.add_attachment(r.name, r.media_type, bytes(r.data), r.log_time, r.create_time)
                res.attachments += 1
            elif kind == "metadata":
                w.add_metadata(r.name, r.metadata)
                res.metadata += 1
        w.close()
    except BaseException:
        w.abandon()
        dst.unlink(missing_ok=True)
        raise
    res.truncated = rd.truncated
    res.corrupt_chunks = rd.corrupt_chunks
    res.error = rd.error
    return res


def recover_in_place(source: str | Path, keep_suffix: str = ".damaged") -> RecoverResult:
    """Rewrite a damaged file under its own name; the original is kept as <name><keep_suffix>."""
    src = Path(source)
    tmp = src.with_name(src.name + ".recovering")
    res = recover(src, tmp)
    kept = src.with_name(src.name + keep_suffix)
    os.replace(src, kept)
    os.replace(tmp, src)
    res.out = src
    return res


class _NotOurLayout(Exception):
    """A file close_in_place cannot close where it stands (it is rewritten instead)."""


_CHUNK_FIXED = struct.Struct("<QQQI")  # message start, end, uncompressed size, crc
_MSG_IN_CHUNK = struct.Struct("<BQH")  # opcode, length, channel id (of a message record in a chunk)


def _chunk_counts(fh, offset: int, length: int) -> dict[int, int] | None:
    """Messages per channel of the chunk record at `offset`, read and checked (CRC); None if damaged."""
    fh.seek(offset + 9)
    body = fh.read(length)
    try:
        start, end, size, crc = _CHUNK_FIXED.unpack_from(body, 0)
        (clen,) = struct.unpack_from("<I", body, 28)
        compression = body[32:32 + clen].decode()
        p = 32 + clen
        (rlen,) = struct.unpack_from("<Q", body, p)
        data = body[p + 8:p + 8 + rlen]
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "":
            raw = data
        else:
            return None
        if len(raw) != size or (crc and zlib.crc32(raw) != crc):
            return None
        counts: dict[int, int] = {}
        q = 0
        while q < len(raw):
            op, rec_len, cid = _MSG_IN_CHUNK.unpack_from(raw, q)
            if op == Opcode.MESSAGE:
                counts[cid] = counts.get(cid, 0) + 1
            q += 9 + rec_len
        return counts if q == len(raw) else None
    except (struct.error, UnicodeDecodeError, zstandard.ZstdError):
        return None


def close_in_place(path: str | Path) -> RecoverResult:
    """Close a capture file that has no summary (cut by a kill) where it stands.

    Keeps every record up to the last complete chunk with its message indexes (and the
    schema, channel, metadata and attachment records between), cuts what follows, and
    appends the summary, footer and magic. A file laid out otherwise (messages outside
    chunks, a data end already written) is rewritten by recover_in_place instead (the
    original kept as <name>.damaged). Already indexed files are left alone; a file cut
    before its header record was whole is left as is with `empty` set (a kill right after
    the file was created: nothing to keep). Not an MCAP file: CaptureError. OSError (disk
    full) propagates; the file is then no worse.
    """
    p = Path(path)
    res = RecoverResult(p, p)
    if is_indexed(p):
        return res
    try:
        return _close_in_place(p, res)
    except _NotOurLayout:
        return recover_in_place(p)  # the original is kept beside it, as `peopleflow recover` does


def _close_in_place(p: Path, res: RecoverResult) -> RecoverResult:
    size = p.stat().st_size
    schemas: list[Schema] = []
    channels: list[Channel] = []
    chunk_indexes: list[ChunkIndex] = []
    attachment_indexes: list[AttachmentIndex] = []
    metadata_indexes: list[MetadataIndex] = []
    counts: dict[int, int] = {}
    start_time, end_time = None, 0
    with open(p, "r+b") as fh:
        magic = fh.read(8)
        if len(magic) < 8 and MAGIC.startswith(magic):
            res.empty = True
            return res
        if magic != MAGIC:
            raise CaptureError(f"{p}: not an MCAP file (bad magic)")
        has_header = False
        offset = good = 8  # good: end of the last whole unit (a record, or a chunk and its indexes)
        pending: tuple[ChunkIndex, dict[int, int]] | None = None  # a chunk whose indexes are being read

        def commit() -> None:
            nonlocal pending, start_time, end_time
            if pending is not None:
                ci, ccounts = pending
                chunk_indexes.append(ci)
                for cid, n in ccounts.items():
                    counts[cid] = counts.get(cid, 0) + n
                if ccounts:
                    start_time = ci.message_start_time if start_time is None else min(start_time, ci.message_start_time)
                    end_time = max(end_time, ci.message_end_time)
                pending = None

        while True:
            fh.seek(offset)
            head = fh.read(9)
            if len(head) < 9:
                break
            op, length = struct.unpack("<BQ", head)
            if offset + 9 + length > size:
                break  # cut inside this record
            if op == Opcode.MESSAGE_INDEX and pending is not None:
                cid, rlen = struct.unpack("<HI", fh.read(6))
                pending[0].message_index_offsets[cid] = offset
                pending[0].message_index_length += 9 + length
                pending[1][cid] = rlen // 16  # (log time, offset) pairs
                offset += 9 + length
                continue
            commit()
            good = offset
            if op == Opcode.CHUNK:
                fixed = fh.read(32)
                m_start, m_end, usize, _crc = _CHUNK_FIXED.unpack_from(fixed, 0)
                (clen,) = struct.unpack_from("<I", fixed, 28)
                compression = fh.read(clen).decode()
                (rlen,) = struct.unpack("<Q", fh.read(8))
                ci = ChunkIndex(message_start_time=m_start, message_end_time=m_end, chunk_start_offset=offset,
                                chunk_length=9 + length, message_index_offsets={}, message_index_length=0,
                                compression=compression, compressed_size=rlen, uncompressed_size=usize)
                pending = (ci, {})
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT):
                stream = ReadDataStream(BytesIO(fh.read(length)))
                if op == Opcode.SCHEMA:
                    schemas.append(Schema.read(stream))
                    res.schemas += 1
                elif op == Opcode.CHANNEL:
                    channels.append(Channel.read(stream))
                    res.channels += 1
                elif op == Opcode.METADATA:
                    md = Metadata.read(stream)
                    metadata_indexes.append(MetadataIndex(offset=offset, length=9 + length, name=md.name))
                    res.metadata += 1
                else:
                    att = Attachment.read(stream)
                    attachment_indexes.append(AttachmentIndex(
                        offset=offset, length=9 + length, create_time=att.create_time, log_time=att.log_time,
                        data_size=len(att.data), name=att.name, media_type=att.media_type))
                    res.attachments += 1
            elif op == Opcode.HEADER:
                has_header = True
            elif op in (Opcode.MESSAGE, Opcode.DATA_END, Opcode.FOOTER, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET,
                        Opcode.CHUNK_INDEX):
                raise _NotOurLayout  # not how the recorder writes: rewrite it instead
            offset += 9 + length
            good = offset
        if not has_header:
            res.empty = True
            return res
        # The last chunk is where a cut would be: check it against its indexes before keeping it.
        if pending is not None:
            ci, ccounts = pending
            if _chunk_counts(fh, ci.chunk_start_offset, ci.chunk_length - 9) == ccounts:
                commit()
                good = offset
            else:
                pending = None
                res.corrupt_chunks += 1
        # Records past the last whole unit are cut; so are channels declared after it (none of
        # their messages made it into a kept chunk, but they are declared, and harmless).
        res.truncated = good < size
        if res.truncated:
            res.error = f"{p}: cut at byte {good} of {size}"
        res.messages = sum(counts.values())
        res.last_log_time = end_time
        stats = Statistics(
            message_count=res.messages, schema_count=len(schemas), channel_count=len(channels),
            attachment_count=len(attachment_indexes), metadata_count=len(metadata_indexes),
            chunk_count=len(chunk_indexes), message_start_time=start_time or 0, message_end_time=end_time,
            channel_message_counts=counts,
        )
        fh.truncate(good)
        fh.seek(good)
        fh.write(summary_tail(good, schemas, channels, stats, chunk_indexes, attachment_indexes, metadata_indexes))
    return res
