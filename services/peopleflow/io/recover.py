"""Turn a truncated or damaged MCAP capture into a valid, indexed one.

The mcap library reads only files with a summary, so a capture cut by a kill
or a power loss is stream-read here record by record (io/capture.py's tolerant
reader: everything before the first damaged record, skipping complete but
corrupt chunks) and rewritten with io/mcap_writer.McapFile: chunked, zstd,
message indexes, chunk indexes, statistics, summary and footer. Schemas,
channels (topics, encodings, metadata), log / publish times, sequence numbers,
attachments and metadata records are kept as they were.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from .capture import MAGIC, CaptureReader
from .mcap_writer import McapFile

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
