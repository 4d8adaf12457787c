"""The compact capture (`[recorder] compact = true`): what it keeps, and its layouts.

The one place that says what a compact recorder stores and that encodes and decodes it
(pure functions on bytes, messages and arrays).

What it keeps. A compact capture keeps what the site measured and what it concluded and
leaves out the intermediates that a replay of its scans recomputes exactly (the chain is
deterministic: tests/test_golden.py): compact keeps scans, odometry, calibration,
background models, detections (positions, scores, legs), tracks, events, status;
foreground, fused points, free space and the Foxglove mirrors are recomputed by a replay
or `export --foxglove`. So

    LEFT_OUT   foreground                   not stored (the recorder still acknowledges and
                                            counts them: `left_out`)
    TRIMMED    detections                   stored without points, free, free_ranges (what
                                            is left is still a detections message: its
                                            channel has the bus schema)
    CODED      scan     ranges -> ranges_mm, layout       when lossless, else as received
               tracks   tracks -> tracks_cols, tracks_layout
    mirrors    no foxglove/* channel at all

and every other message is stored as received.

A coded message is the same msgpack map with the coded field replaced, in its place, by
its packed form and a field naming the layout right after it. It is stored so only when
that is lossless for the whole message: `compact_payload` returns None (store the payload
as received) unless the expanded record re-encodes to the received payload byte for byte
(msgspec's encoding, as every peopleflow producer writes it). So
`expand_payload(compact_payload(p, m)) == p` whenever it applies, and a reader hands out
exactly what crossed the bus.

Scans: layout "mm-delta16": the zigzag codes of the differences between neighbouring
beams' integer millimetres (the first against 0) as uint16, in two byte planes: every
code's low byte, then every code's high byte; 0 mm = NaN (no return). Layout
"mm-delta32": the same as uint32 in four byte planes (low byte first), used for the whole
scan when a difference does not fit 16 bits (beyond 32.767 m). zigzag(d) = 2d for d >= 0,
-2d - 1 for d < 0. A value of m mm (0 < m < 2**20, up to 1,048 m) is float32(m) /
float32(1000), the float32 nearest to m / 1000 (the same as float64 m / 1000 rounded to
float32, for each such m: the tests check them all): what the SICK and Hokuyo readers and
drivers produce. A scan is coded only when every finite range is a whole number of
millimetres above 0 and every no-return is exactly numpy's NaN (no negatives, 0.0 or
infinities); its intensities stay float32. Byte planes put the nearly constant high bytes
of small differences next to each other, which zstd squeezes much harder than interleaved
int16 (a 1,081-beam SICK scan of the simulated hall, zstd 3 in 1 MiB chunks: float32
2,494 B, uint16 mm 1,749 B, int16 differences 1,247 B, zigzag differences in planes
1,007 B).

Tracks: layout "cols-1e4", the tracks as columns. The tracking stage publishes its floats
at the resolution tracks.csv prints (stages.TRACK_DECIMALS: 1e-4 m, m/s, rad), so each is
q / 10000 for an integer q. `tracks_cols` holds, for n tracks (each with the keys of
stages.track_dict, in its order: TRACK_KEYS, optionally followed by sx, sy):

    n                   uint32
    flags               n bytes: bit 0 state "stop" (else "walk"), bit 1 coasting,
                        bits 2-3 the number of legs, bit 4 sx and sy present
    32-bit block        zigzag codes as uint32 in four byte planes (as a scan's) of, in
                        this order: id[n], x[n], y[n], vx[n], vy[n], heading[n],
                        (frame - age)[n], (age - hits)[n], first_x[n], first_y[n],
                        last_x[n], last_y[n], then every leg's x, y (tracks in order), then
                        sx, sy of the tracks that have them; floats as q (v = q / 10000)
    64-bit block        int64 in eight byte planes: first_ns[n], (stamp_ns - last_ns)[n]

(frame - age and age - hits stay the same from frame to frame while a track is seen, as do
first_ns, first_x and first_y: zstd finds them in the frame before). A tracks message is
coded only when every track has exactly those keys and types (floats finite and whole in
1e-4, every q and code within 32 bits), else it is stored as received.

The capture channels of coded messages carry the schemas of schemas/capture-records/
(`scan_compact`, `tracks_compact`: the bus kind's fields, either form of the coded field);
the bus only ever carries the plain kinds.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from operator import itemgetter
from typing import Any

import numpy as np

from .. import messages
from .mcap_writer import MESSAGE_ENCODING, SCHEMA_ENCODING, ChannelSpec, bus_channel

LAYOUT16 = "mm-delta16"
LAYOUT32 = "mm-delta32"
LAYOUTS = (LAYOUT16, LAYOUT32)
TRACKS_LAYOUT = "cols-1e4"
MAX_MM = (1 << 20) - 1  # 1,048 m: float32 holds every whole millimetre below, and r * 1000 finds it back
_K = np.float32(1000.0)
_ZERO = np.float32(0.0)
_MAX = np.float32(MAX_MM)

LEFT_OUT = frozenset({"foreground"})  # kinds a compact capture does not store
TRIMMED = {"detections": ("points", "free", "free_ranges")}  # kind -> fields a compact capture leaves out


class LayoutError(messages.MessageError):
    """A compact record that does not decode (unknown layout, bytes of the wrong length)."""


# --- integer arrays as zigzag codes in byte planes ---


def _zigzag(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.int64)
    return (v << 1) ^ (v >> 63)  # small magnitudes, either sign, to small codes


def _unzigzag(z: np.ndarray) -> np.ndarray:
    z = z.astype(np.int64)
    return (z >> 1) ^ -(z & 1)


def _planes(codes: np.ndarray, width: int) -> bytes:
    """Unsigned codes (fitting `width` bytes) as byte planes: every code's lowest byte, then the next ..."""
    return codes.astype(f"<u{width}").view(np.uint8).reshape(-1, width).T.tobytes()


def _unplanes(data: bytes | memoryview, width: int) -> np.ndarray:
    b = np.frombuffer(data, dtype=np.uint8)
    return b.reshape(width, -1).T.copy().view(f"<u{width}").ravel()


# --- scans: ranges as integer millimetres ---


def ranges_of_mm(mm: np.ndarray) -> np.ndarray:
    """Integer millimetres -> float32 metres, float32(m) / float32(1000) (0 -> NaN)."""
    mm = np.asarray(mm)
    r = mm.astype(np.float32)
    r /= _K
    r[mm == 0] = np.nan
    return r


def mm_of_ranges(ranges: np.ndarray) -> np.ndarray | None:
    """float32 metres -> integer millimetres (NaN -> 0) when ranges_of_mm gives the same
    float32 bytes back (numpy's NaN bit pattern included), else None."""
    r = np.asarray(ranges, dtype="<f4")
    q = r * _K  # float32: within 0.13 of m for r = float32(m / 1000), m < 2**20
    np.rint(q, out=q)
    np.fmax(q, _ZERO, out=q)  # NaN -> 0 (fmax ignores NaN); negatives -> 0, then the check refuses them
    np.fmin(q, _MAX, out=q)  # inf and absurd ranges: clipped, then refused by the check
    back = q / _K  # q holds whole numbers below 2**20, exactly: this is ranges_of_mm, without a cast
    back[q == _ZERO] = np.nan
    if back.tobytes() != r.tobytes():
        return None
    return q.astype(np.int32)


def encode_mm(mm: np.ndarray) -> tuple[str, bytes]:
    """(layout, bytes) of integer millimetres (0..MAX_MM)."""
    mm = np.asarray(mm, dtype=np.int64)
    d = mm.copy()
    d[1:] -= mm[:-1]
    z = _zigzag(d)
    if not z.size or int(z.max()) <= 0xFFFF:
        return LAYOUT16, _planes(z, 2)
    return LAYOUT32, _planes(z, 4)


def decode_mm(layout: str, data: bytes) -> np.ndarray:
    """Integer millimetres (int32) of a compact scan's bytes."""
    if layout == LAYOUT16:
        width = 2
    elif layout == LAYOUT32:
        width = 4
    else:
        raise LayoutError(f"unknown layout {layout!r} (expected one of {', '.join(LAYOUTS)})")
    if len(data) % width:
        raise LayoutError(f"{layout}: {len(data)} bytes is not a whole number of {width}-byte codes")
    return np.cumsum(_unzigzag(_unplanes(data, width)), dtype=np.int32)


def encode_ranges(ranges: np.ndarray) -> tuple[str, bytes] | None:
    """(layout, bytes) of float32 ranges when they are stored losslessly that way, else None."""
    mm = mm_of_ranges(ranges)
    return None if mm is None else encode_mm(mm)


def decode_ranges(layout: str, data: bytes) -> np.ndarray:
    """float32 metres (0 mm -> NaN) of a compact scan's bytes."""
    return ranges_of_mm(decode_mm(layout, data))


def _pack_scan(raw: Any, _msg: dict[str, Any]) -> tuple[str, bytes] | None:
    if not isinstance(raw, bytes) or len(raw) % 4:
        return None
    return encode_ranges(np.frombuffer(raw, dtype="<f4"))


def _unpack_scan(layout: str, data: bytes, _msg: dict[str, Any]) -> bytes:
    return messages.f32_bytes(decode_ranges(layout, data))


# --- tracks: columns of integers in 1e-4 ---

TRACK_SCALE = 10_000.0  # a track's float v is stored as q = v * TRACK_SCALE, whole (stages.TRACK_DECIMALS)
TRACK_KEYS = ("id", "x", "y", "vx", "vy", "heading", "state", "age", "hits", "coasting", "legs",
              "first_ns", "first_x", "first_y", "last_ns", "last_x", "last_y")  # stages.track_dict's order
TRACK_KEYS_SXY = (*TRACK_KEYS, "sx", "sy")
_STOP, _COASTING, _LEGS_SHIFT, _SXY = 1, 2, 2, 16
_TYPES = (int, float, float, float, float, float, str, int, int, bool, list, int, float, float, int, float, float)
_TYPES_SXY = (*_TYPES, float, float)
_FLOATS = itemgetter(1, 2, 3, 4, 5, 12, 13, 15, 16)  # x, y, vx, vy, heading, first_x, first_y, last_x, last_y
_OTHERS = itemgetter(0, 6, 7, 8, 9, 10, 11, 14)  # id, state, age, hits, coasting, legs, first_ns, last_ns


def _pack_tracks(tracks: Any, msg: dict[str, Any]) -> tuple[str, bytes] | None:
    """(layout, bytes) of a tracks message's tracks when every one is of the tracking stage's
    form (keys, order, types, floats whole in 1e-4, everything within its width), else None.
    Pure Python: a tracks message holds a few dozen numbers, too few for numpy's call costs."""
    frame, stamp = msg.get("frame"), msg.get("stamp_ns")
    if type(tracks) is not list or type(frame) is not int or type(stamp) is not int:
        return None
    n = len(tracks)
    flags = bytearray(n)
    rows: list[tuple] = []  # per track its 9 floats (_FLOATS)
    ids: list[int] = []
    since: list[int] = []  # frame - age
    misses: list[int] = []  # age - hits
    firsts: list[int] = []
    lasts: list[int] = []  # stamp_ns - last_ns
    legs: list[float] = []
    sxy: list[float] = []
    for i, t in enumerate(tracks):
        if type(t) is not dict:
            return None
        vals = tuple(t.values())
        types = tuple(map(type, vals))
        if types == _TYPES and tuple(t) == TRACK_KEYS:
            f = 0
        elif types == _TYPES_SXY and tuple(t) == TRACK_KEYS_SXY:
            f = _SXY
            sxy += vals[17:]
        else:
            return None
        ident, state, age, hits, coasting, lg, first_ns, last_ns = _OTHERS(vals)
        if state == "stop":
            f |= _STOP
        elif state != "walk":
            return None
        if coasting:
            f |= _COASTING
        if len(lg) > 3:
            return None
        for leg in lg:
            if type(leg) is not list or len(leg) != 2:
                return None
            legs += leg
        flags[i] = f | (len(lg) << _LEGS_SHIFT)
        rows.append(_FLOATS(vals))
        ids.append(ident)
        since.append(frame - age)
        misses.append(age - hits)
        firsts.append(first_ns)
        lasts.append(stamp - last_ns)
    extra = legs + sxy
    if not all(type(v) is float for v in extra):
        return None
    cols = [v for col in zip(*rows, strict=True) for v in col]  # column after column
    floats = cols + extra
    try:
        q = [round(v * TRACK_SCALE) for v in floats]
    except (ValueError, OverflowError):  # NaN, inf
        return None
    m = len(q)
    if _f64(m, [v / TRACK_SCALE for v in q]) != _f64(m, floats):
        return None  # not whole in 1e-4 (or -0.0: it would come back as 0.0)
    values = ids + q[:5 * n] + since + misses + q[5 * n:]
    codes = [v << 1 if v >= 0 else ~v << 1 | 1 for v in values]  # zigzag
    try:
        c32 = struct.pack(f"<{len(codes)}I", *codes)  # refuses what does not fit 32 bits
        c64 = struct.pack(f"<{2 * n}q", *firsts, *lasts)
    except struct.error:
        return None
    return TRACKS_LAYOUT, b"".join([n.to_bytes(4, "little"), flags, *_byte_planes(c32, 4), *_byte_planes(c64, 8)])


def _f64(n: int, values: list[float]) -> bytes:
    return struct.pack(f"<{n}d", *values)


def _byte_planes(data: bytes, width: int) -> list[bytes]:
    return [data[k::width] for k in range(width)]


def _interleave(data: bytes | memoryview, width: int) -> bytes:
    """Byte planes back to `width`-byte little-endian words."""
    size = len(data) // width
    out = bytearray(len(data))
    for k in range(width):
        out[k::width] = data[k * size:(k + 1) * size]
    return bytes(out)


def _unpack_tracks(layout: str, data: bytes, msg: dict[str, Any]) -> list[dict[str, Any]]:
    if layout != TRACKS_LAYOUT:
        raise LayoutError(f"unknown tracks layout {layout!r} (expected {TRACKS_LAYOUT})")
    frame, stamp = msg.get("frame"), msg.get("stamp_ns")
    if type(frame) is not int or type(stamp) is not int:
        raise LayoutError("a compact tracks record needs an integer frame and stamp_ns")
    if len(data) < 4:
        raise LayoutError(f"{layout}: {len(data)} bytes: no track count")
    n = int.from_bytes(data[:4], "little")
    flags = data[4:4 + n]
    nlegs = [(f >> _LEGS_SHIFT) & 3 for f in flags]
    m32 = 12 * n + 2 * sum(nlegs) + 2 * sum(1 for f in flags if f & _SXY)
    at = 4 + n + 4 * m32
    if len(flags) != n or len(data) != at + 16 * n:
        raise LayoutError(f"{layout}: {len(data)} bytes do not hold {n} tracks")
    view = memoryview(data)
    c32 = [c >> 1 ^ -(c & 1) for c in struct.unpack(f"<{m32}I", _interleave(view[4 + n:at], 4))]
    c64 = struct.unpack(f"<{2 * n}q", _interleave(view[at:], 8))
    fl = [v / TRACK_SCALE for v in c32[n:6 * n]] + [v / TRACK_SCALE for v in c32[8 * n:]]
    ident, since, misses = c32[:n], c32[6 * n:7 * n], c32[7 * n:8 * n]
    x, y, vx, vy, hd, fx, fy, lx, ly = (fl[k * n:(k + 1) * n] for k in range(9))
    rest = iter(fl[9 * n:])
    out = []
    for i, f in enumerate(flags):
        age = frame - since[i]
        out.append({
            "id": ident[i], "x": x[i], "y": y[i], "vx": vx[i], "vy": vy[i], "heading": hd[i],
            "state": "stop" if f & _STOP else "walk", "age": age, "hits": age - misses[i],
            "coasting": bool(f & _COASTING), "legs": [[next(rest), next(rest)] for _ in range(nlegs[i])],
            "first_ns": c64[i], "first_x": fx[i], "first_y": fy[i],
            "last_ns": stamp - c64[n + i], "last_x": lx[i], "last_y": ly[i],
        })
    for d, f in zip(out, flags, strict=True):
        if f & _SXY:
            d["sx"], d["sy"] = next(rest), next(rest)
    return out


# --- the coded kinds ---


@dataclass(frozen=True)
class Coded:
    """One message kind's field stored packed in a compact capture."""

    kind: str  # the bus kind
    field: str  # the field as on the bus
    packed_field: str  # its packed form in the capture
    layout_field: str  # which layout packed_field has
    schema: str  # the capture channel's schema: schemas/capture-records/<schema>.json
    pack: Callable[[Any, dict[str, Any]], tuple[str, bytes] | None]  # (field value, message) -> (layout, bytes)
    unpack: Callable[[str, bytes, dict[str, Any]], Any]  # (layout, bytes, record) -> field value

    def is_compact(self, msg: dict[str, Any]) -> bool:
        return self.packed_field in msg and self.field not in msg


CODED = {
    "scan": Coded("scan", "ranges", "ranges_mm", "layout", "scan_compact", _pack_scan, _unpack_scan),
    "tracks": Coded("tracks", "tracks", "tracks_cols", "tracks_layout", "tracks_compact", _pack_tracks, _unpack_tracks),
}
SCHEMA_KINDS = {c.schema: c.kind for c in CODED.values()}  # capture schema name -> the kind its messages are




def compact_rule(kind: str | None) -> str:
    """What a compact capture does with messages of `kind`: "code" (stored as a compact record
    where lossless), "trim" (stored without some fields), "leave" (not stored) or "" (stored
    as received)."""
    if kind in CODED:
        return "code"
    if kind in TRIMMED:
        return "trim"
    return "leave" if kind in LEFT_OUT else ""


# --- schemas and channels ---


@cache
def compact_schema_text(schema: str) -> str:
    """schemas/capture-records/<schema>.json as written (what a compact capture's channels carry)."""
    return messages.SCHEMA_DIR.joinpath("capture-records", f"{schema}.json").read_text(encoding="utf-8")


def compact_channel(topic: str, kind: str) -> ChannelSpec | None:
    """The capture channel of a compact recorder for a key carrying `kind` (None: stored as
    any recorder stores it)."""
    c = CODED.get(kind)
    if c is not None:
        return ChannelSpec(topic, MESSAGE_ENCODING, c.schema, SCHEMA_ENCODING,
                           compact_schema_text(c.schema).encode("utf-8"))
    left_out = TRIMMED.get(kind)
    if left_out is not None:  # still the bus kind's schema; the metadata says what is not there
        spec = bus_channel(topic, kind)
        return ChannelSpec(spec.topic, spec.message_encoding, spec.schema_name, spec.schema_encoding,
                           spec.schema_data, (("left_out", ",".join(left_out)),))
    return None


# --- whole messages ---


def is_compact(msg: dict[str, Any]) -> bool:
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    return c is not None and c.is_compact(msg)


def compact_record(msg: dict[str, Any]) -> dict[str, Any] | None:
    """The compact record of a decoded message (same keys in the same order, the coded field
    -> its packed field + layout field), or None when that would not be lossless (or the
    kind has no coded field, or the message lacks it)."""
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    if c is None or c.field not in msg or c.packed_field in msg or c.layout_field in msg:
        return None
    packed = c.pack(msg[c.field], msg)
    if packed is None:
        return None
    layout, data = packed
    out: dict[str, Any] = {}
    for k, v in msg.items():
        if k == c.field:
            out[c.packed_field] = data
            out[c.layout_field] = layout
        else:
            out[k] = v
    return out


def expand_record(msg: dict[str, Any]) -> dict[str, Any]:
    """The message a compact record was made from (keys in their order); any other message
    is returned as it is. Raises LayoutError for a record that does not decode."""
    c = CODED.get(msg.get("kind"))  # type: ignore[arg-type]
    if c is None or not c.is_compact(msg):
        return msg
    data = msg[c.packed_field]
    if not isinstance(data, bytes):
        raise LayoutError(f"{c.kind}.{c.packed_field} must be binary")
    value = c.unpack(str(msg.get(c.layout_field)), data, msg)
    out: dict[str, Any] = {}
    for k, v in msg.items():
        if k == c.packed_field:
            out[c.field] = value
        elif k != c.layout_field:
            out[k] = v
    return out


def scan_ranges(msg: dict[str, Any]) -> np.ndarray:
    """float32 ranges of a scan message or of a compact scan record (KeyError: neither)."""
    c = CODED["scan"]
    if c.is_compact(msg):
        return decode_ranges(str(msg.get(c.layout_field)), bytes(msg[c.packed_field]))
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


def trimmed_payload(msg: dict[str, Any]) -> bytes | None:
    """What a compact capture stores of a message of a TRIMMED kind (`msg`: decoded whole):
    the message without the fields it leaves out (None: it has none of them, store it as
    received)."""
    drop = TRIMMED.get(msg.get("kind"))  # type: ignore[arg-type]
    if not drop or not any(f in msg for f in drop):
        return None
    return messages.encode({k: v for k, v in msg.items() if k not in drop}, check=False)
