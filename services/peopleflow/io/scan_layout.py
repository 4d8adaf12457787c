"""The compact layout of a capture: ranges as integer millimetres, delta coded.

The one place that encodes and decodes it (pure functions on bytes and arrays). A
recorder with `[recorder] compact = true` stores a message that carries float32 ranges
as the same msgpack map with that field replaced, in its place, by its millimetre form
and a field naming the layout right after it:

    scan         ranges       -> ranges_mm, layout            0 mm = NaN (no return)
    detections   free_ranges  -> free_ranges_mm, free_layout  0 mm = +inf (no return)

    layout "mm-delta16": the zigzag codes of the differences between neighbouring
        values' integer millimetres (the first against 0) as uint16, in two byte
        planes: every code's low byte, then every code's high byte.
    layout "mm-delta32": the same as uint32 in four byte planes (low byte first), used
        for the whole array when a difference does not fit 16 bits (beyond 32.767 m).

    zigzag(d) = 2d for d >= 0, -2d - 1 for d < 0. A value of m mm (0 < m < 2**20, up to
    1,048 m) is float32(m) / float32(1000), the float32 nearest to m / 1000 (the same as
    float64 m / 1000 rounded to float32, for each such m: the tests check them all): what
    the SICK and Hokuyo readers and drivers produce, and so fusion's per-bin minima of them.

Byte planes put the nearly constant high bytes of small differences next to each other,
which zstd squeezes much harder than interleaved int16 (a 1,081-beam SICK scan of the
simulated hall, zstd 3 in 1 MiB chunks: float32 2,494 B, uint16 mm 1,749 B, int16
differences 1,247 B, zigzag differences in planes 1,007 B).

A message is stored compact only when that is lossless for the whole message:
`compact_payload` returns None (store the payload as received) unless the ranges decode
back to the identical float32 bytes (every finite value a whole number of millimetres
above 0, the no-return value exactly numpy's NaN / +inf; no negatives, 0.0 or the other
non-finite value) and re-encoding the expanded map gives the received payload byte for
byte (msgspec's encoding, as every peopleflow producer writes it). So
`expand_payload(compact_payload(p, m)) == p` whenever it applies, and a reader hands out
exactly what crossed the bus. A scan's intensities stay float32.

The capture channels of such messages carry the schemas of schemas/capture-records/
(`scan_compact`, `detections_compact`: the bus kind's fields, either form of the coded
field); the bus only ever carries the plain kinds.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from .. import messages
from .mcap_writer import MESSAGE_ENCODING, SCHEMA_ENCODING, ChannelSpec

LAYOUT16 = "mm-delta16"
LAYOUT32 = "mm-delta32"
LAYOUTS = (LAYOUT16, LAYOUT32)
MAX_MM = (1 << 20) - 1  # 1,048 m: float32 holds every whole millimetre below, and r * 1000 finds it back
_K = np.float32(1000.0)
_ZERO = np.float32(0.0)
_MAX = np.float32(MAX_MM)


@dataclass(frozen=True)
class Coded:
    """One message kind's field stored in millimetres in a compact capture."""

    kind: str  # the bus kind
    field: str  # float32 metres on the bus
    mm_field: str  # its millimetre form in the capture
    layout_field: str  # which layout mm_field has
    none: float  # the float32 value 0 mm stands for (no return)
    schema: str  # the capture channel's schema: schemas/capture-records/<schema>.json

    def is_compact(self, msg: dict[str, Any]) -> bool:
        return self.mm_field in msg and self.field not in msg


CODED = {
    "scan": Coded("scan", "ranges", "ranges_mm", "layout", float("nan"), "scan_compact"),
    "detections": Coded("detections", "free_ranges", "free_ranges_mm", "free_layout", float("inf"), "detections_compact"),
}
SCHEMA_KINDS = {c.schema: c.kind for c in CODED.values()}  # capture schema name -> the kind its messages are
COMPACT_SCHEMA = CODED["scan"].schema


class LayoutError(messages.MessageError):
    """A compact record that does not decode (unknown layout, bytes of the wrong length)."""


# --- arrays ---


def ranges_of_mm(mm: np.ndarray, none: float = float("nan")) -> np.ndarray:
    """Integer millimetres -> float32 metres, float32(m) / float32(1000) (0 -> `none`)."""
    mm = np.asarray(mm)
    r = mm.astype(np.float32)
    r /= _K
    r[mm == 0] = np.float32(none)
    return r


def mm_of_ranges(ranges: np.ndarray, none: float = float("nan")) -> np.ndarray | None:
    """float32 metres -> integer millimetres (`none` -> 0) when ranges_of_mm gives the same
    float32 bytes back (the bit pattern of `none` included), else None."""
    r = np.asarray(ranges, dtype="<f4")
    q = r * _K  # float32: within 0.13 of m for r = float32(m / 1000), m < 2**20
    np.rint(q, out=q)
    if none == np.inf:
        q[q == np.inf] = _ZERO
    np.fmax(q, _ZERO, out=q)  # NaN -> 0 (fmax ignores NaN); negatives -> 0, then the check refuses them
    np.fmin(q, _MAX, out=q)  # inf and absurd ranges: clipped, then refused by the check
    back = q / _K  # q holds whole numbers below 2**20, exactly: this is ranges_of_mm, without a cast
    back[q == _ZERO] = np.float32(none)
    if back.tobytes() != r.tobytes():
        return None
    return q.astype(np.int32)


def encode_mm(mm: np.ndarray) -> tuple[str, bytes]:
    """(layout, bytes) of integer millimetres (0..MAX_MM)."""
    mm = np.asarray(mm, dtype=np.int32)
    d = mm.copy()
    d[1:] -= mm[:-1]
    z = d << 1
    z ^= d >> 31  # zigzag: small magnitudes, either sign, to small codes
    if not z.size or int(z.max()) <= 0xFFFF:
        layout, dtype, width = LAYOUT16, "<u2", 2
    else:
        layout, dtype, width = LAYOUT32, "<u4", 4
    return layout, z.astype(dtype).view(np.uint8).reshape(-1, width).T.tobytes()  # byte planes


def decode_mm(layout: str, data: bytes) -> np.ndarray:
    """Integer millimetres (int32) of a compact record's bytes."""
    if layout == LAYOUT16:
        width, dtype = 2, "<u2"
    elif layout == LAYOUT32:
        width, dtype = 4, "<u4"
    else:
        raise LayoutError(f"unknown layout {layout!r} (expected one of {', '.join(LAYOUTS)})")
    b = np.frombuffer(data, dtype=np.uint8)
    if b.size % width:
        raise LayoutError(f"{layout}: {b.size} bytes is not a whole number of {width}-byte codes")
    z = b.reshape(width, -1).T.copy().view(dtype).ravel().astype(np.int32)  # planes -> codes
    d = z >> 1
    d ^= -(z & 1)
    return np.cumsum(d, dtype=np.int32)


def encode_ranges(ranges: np.ndarray, none: float = float("nan")) -> tuple[str, bytes] | None:
    """(layout, bytes) of float32 ranges when they are stored losslessly that way, else None."""
    mm = mm_of_ranges(ranges, none)
    return None if mm is None else encode_mm(mm)


def decode_ranges(layout: str, data: bytes, none: float = float("nan")) -> np.ndarray:
    """float32 metres (0 mm -> `none`) of a compact record's bytes."""
    return ranges_of_mm(decode_mm(layout, data), none)


# --- schemas and channels ---


@cache
def compact_schema_text(schema: str) -> str:
    """schemas/capture-records/<schema>.json as written (what a compact capture's channels carry)."""
    return messages.SCHEMA_DIR.joinpath("capture-records", f"{schema}.json").read_text(encoding="utf-8")


def compact_channel(topic: str, kind: str) -> ChannelSpec | None:
    """The capture channel of a compact recorder for a key carrying `kind` (None: not a coded kind)."""
    c = CODED.get(kind)
    if c is None:
        return None
    return ChannelSpec(topic, MESSAGE_ENCODING, c.schema, SCHEMA_ENCODING, compact_schema_text(c.schema).encode("utf-8"))


# --- whole messages ---


def is_compact(msg: dict[str, Any]) -> bool:
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    return c is not None and c.is_compact(msg)


def compact_record(msg: dict[str, Any]) -> dict[str, Any] | None:
    """The compact record of a decoded message (same keys in the same order, the coded field
    -> its mm field + layout field), or None when that would not be lossless (or the kind
    has no coded field, or the message lacks it)."""
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    if c is None:
        return None
    raw = msg.get(c.field)
    if not isinstance(raw, bytes) or c.mm_field in msg or c.layout_field in msg or len(raw) % 4:
        return None
    coded = encode_ranges(np.frombuffer(raw, dtype="<f4"), c.none)
    if coded is None:
        return None
    layout, data = coded
    out: dict[str, Any] = {}
    for k, v in msg.items():
        if k == c.field:
            out[c.mm_field] = data
            out[c.layout_field] = layout
        else:
            out[k] = v
    return out


def expand_record(msg: dict[str, Any]) -> dict[str, Any]:
    """The message a compact record was made from (keys in their order, float32 ranges);
    any other message is returned as it is. Raises LayoutError for a record that does not
    decode."""
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    if c is None or not c.is_compact(msg):
        return msg
    data = msg[c.mm_field]
    if not isinstance(data, bytes):
        raise LayoutError(f"{c.kind}.{c.mm_field} must be binary")
    ranges = messages.f32_bytes(decode_ranges(str(msg.get(c.layout_field)), data, c.none))
    out: dict[str, Any] = {}
    for k, v in msg.items():
        if k == c.mm_field:
            out[c.field] = ranges
        elif k != c.layout_field:
            out[k] = v
    return out


def scan_ranges(msg: dict[str, Any]) -> np.ndarray:
    """float32 ranges of a scan message or of a compact scan record (KeyError: neither)."""
    c = CODED["scan"]
    if c.is_compact(msg):
        return decode_ranges(str(msg.get(c.layout_field)), bytes(msg[c.mm_field]), c.none)
    return np.frombuffer(msg["ranges"], dtype="<f4")


def compact_payload(payload: bytes, msg: dict[str, Any]) -> bytes | None:
    """The encoded compact record of a received payload (`msg`: that payload decoded), or
    None when storing it that way would not give back `payload` byte for byte."""
    rec = compact_record(msg)
    if rec is None or messages.encode(msg, check=False) != payload:  # not msgspec's form: keep as received
        return None
    return messages.encode(rec, check=False)


def expand_payload(data: bytes) -> bytes:
    """The payload a compact record was made from (other payloads as they are)."""
    try:
        msg = messages.decode(data, check=False)
    except messages.MessageError:
        return data
    if not isinstance(msg, dict) or not is_compact(msg):
        return data
    return messages.encode(expand_record(msg), check=False)
