"""SICK CoLa-A / CoLa-B: framing, command encoding and LMDscandata decoding. Pure: bytes in, data out.

CoLa-A (ASCII): STX (0x02) + "sMN SetAccessMode 03 F4724744" + ETX (0x03). Numbers
are hex tokens (unsigned, two's complement for signed fields) or "+123"/"-45"
decimal; strings are "LENGTH TEXT" with a hex length.

CoLa-B (binary): 02 02 02 02 + uint32 big-endian payload length + payload + 1-byte
XOR of the payload. The payload starts with the same ASCII "sSN LMDscandata "
and continues with big-endian binary fields.

LMDscandata layout (both encodings, field by field; CoLa-B widths):
  version u16, device number u16, serial u32, device status 2 x u8,
  telegram counter u16, scan counter u16, time since start-up u32 (us, the scan),
  time of transmission u32 (us), digital inputs 2 x u8, digital outputs 2 x u8,
  reserved / layer angle i16, scan frequency u32 (1/100 Hz),
  measurement frequency u32 (100 Hz), encoders u16 + that many (position u32,
  speed i16) -- which shifts every later field --, 16-bit channels u16 + that many
  (name 5 chars, scale f32, offset f32, start angle i32 (1/10000 deg), step u16
  (1/10000 deg), count u16, count x u16), 8-bit channels u16 + the same with u8
  values, then optional blocks each behind a u16 flag: position, device name,
  comment, time (year u16, month, day, hour, minute, second u8, microseconds u32),
  event info.

Angles: SICK's start angle counts from the scanner's right-hand side (90 deg is straight
ahead); this project's sensor frame has 0 straight ahead, so angle = sick_angle - 90 deg
(a start of -45 deg is -135 deg here). Distances are millimetres * scale + offset; 0
means no return.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

STX = 0x02
ETX = 0x03
COLA_B_MAGIC = b"\x02\x02\x02\x02"
MAX_FRAME = 65536  # larger than any LMS1xx/TiM/LMS5xx scan telegram; longer = garbage
# Client login level 3 ("authorised client") and its documented password hash.
LOGIN_LEVEL = 3
LOGIN_PASSWORD = 0xF4724744
DEVICE_STATUS_TEXT = {0: "ok", 1: "error", 2: "pollution warning", 4: "pollution error"}


class ColaError(ValueError):
    """A telegram that cannot be decoded (truncated, malformed, wrong field count)."""


# ---------------------------------------------------------------- framing


def xor_checksum(payload: bytes | bytearray | memoryview) -> int:
    # Python-level XOR over ~1 kB would cost ~50 us a frame; numpy keeps it at a few us.
    arr = np.frombuffer(payload, dtype=np.uint8)
    return int(np.bitwise_xor.reduce(arr)) if arr.size else 0


def frame_b(payload: bytes) -> bytes:
    return COLA_B_MAGIC + struct.pack(">I", len(payload)) + payload + bytes([xor_checksum(payload)])


def frame_a(payload: bytes) -> bytes:
    return bytes([STX]) + payload + bytes([ETX])


def frame(payload: bytes, binary: bool) -> bytes:
    return frame_b(payload) if binary else frame_a(payload)


def _looks_like_telegram(head: bytes | bytearray) -> bool:
    """Every CoLa telegram starts 's' + two command letters + ' ' (e.g. "sSN ", "sFA ")."""
    n = len(head)
    if n >= 1 and head[0] != 0x73:  # 's'
        return False
    return all(0x41 <= head[i] <= 0x5A for i in range(1, min(n, 3)))


class _Framer:
    """The byte buffer and counters both CoLa framers share."""

    def __init__(self, max_len: int = MAX_FRAME):
        self.buf = bytearray()
        self.max_len = max_len
        self.damaged = 0
        self.garbage_bytes = 0
        self.frames_ok = 0

    def feed(self, data: bytes) -> None:
        self.buf += data

    def pending(self) -> int:
        return len(self.buf)

    def clear(self) -> None:
        self.buf.clear()


class ColaBFramer(_Framer):
    """Splits a CoLa-B byte stream into payloads; resynchronises after garbage.

    `feed(data)` then iterate `frames()`. Bad checksums and implausible headers are
    counted in `damaged`; bytes skipped while hunting for the next frame in
    `garbage_bytes`. After a bad frame the search restarts one byte after its magic,
    so a truncated frame never costs the frame that follows it.
    """

    def pending_telegram(self) -> bool:
        """True if the buffer holds the start of a telegram (counted as damaged at a disconnect)."""
        i = self.buf.find(COLA_B_MAGIC)
        return i >= 0 and (len(self.buf) < i + 9 or _looks_like_telegram(self.buf[i + 8 : i + 12]))

    def frames(self) -> Iterator[bytes]:
        buf = self.buf
        while True:
            i = buf.find(COLA_B_MAGIC)
            if i < 0:
                # Keep a possible partial magic at the end.
                keep = 0
                for k in (3, 2, 1):
                    if len(buf) >= k and buf[-k:] == COLA_B_MAGIC[:k]:
                        keep = k
                        break
                self.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return
            if i:
                self.garbage_bytes += i
                del buf[:i]
            if len(buf) < 8:
                return
            (n,) = struct.unpack_from(">I", buf, 4)
            head = buf[8 : 8 + min(n, 4)]
            if n < 4 or n > self.max_len or not _looks_like_telegram(head):
                self._skip_bad(plausible=False)
                continue
            if len(buf) < 8 + n + 1:
                return
            payload = bytes(buf[8 : 8 + n])
            if xor_checksum(payload) != buf[8 + n]:
                self._skip_bad(plausible=True)
                continue
            del buf[: 8 + n + 1]
            self.frames_ok += 1
            yield payload

    def _skip_bad(self, plausible: bool) -> None:
        if plausible:
            self.damaged += 1
        else:
            self.garbage_bytes += 1
        del self.buf[:1]


class ColaAFramer(_Framer):
    """Splits a CoLa-A byte stream (STX ... ETX) into payloads.

    A new STX before the ETX means the previous telegram was cut short: it is
    counted as damaged if it looked like a telegram, else as garbage.
    """

    def pending_telegram(self) -> bool:
        i = self.buf.find(STX)
        return i >= 0 and _looks_like_telegram(self.buf[i + 1 : i + 4])

    def frames(self) -> Iterator[bytes]:
        buf = self.buf
        while True:
            i = buf.find(STX)
            if i < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                return
            if i:
                self.garbage_bytes += i
                del buf[:i]
            j = buf.find(ETX, 1)
            k = buf.find(STX, 1, j if j >= 0 else len(buf))
            if k > 0:  # restarted before the end: the first one is cut short
                self._drop(k)
                continue
            if j < 0:
                if len(buf) > self.max_len:
                    self._drop(len(buf))
                return
            payload = bytes(buf[1:j])
            del buf[: j + 1]
            if not _looks_like_telegram(payload[:4]):
                self.garbage_bytes += len(payload) + 2
                continue
            self.frames_ok += 1
            yield payload

    def _drop(self, n: int) -> None:
        if _looks_like_telegram(self.buf[1:4]):
            self.damaged += 1
        else:
            self.garbage_bytes += n
        del self.buf[:n]


def make_framer(binary: bool) -> ColaBFramer | ColaAFramer:
    return ColaBFramer() if binary else ColaAFramer()


# ---------------------------------------------------------------- commands

# Typed arguments for commands: (code, value). Codes follow struct: B H I b h i f;
# "s" is a string with a length prefix (u16 in CoLa-B, hex in CoLa-A); "t" is a
# bare token / fixed characters (e.g. a channel name).
Arg = tuple[str, Any]

_WIDTH = {"B": 1, "H": 2, "I": 4, "b": 1, "h": 2, "i": 4, "f": 4}


def encode_args_a(args: Sequence[Arg]) -> bytes:
    out = []
    for code, v in args:
        if code in "BHI":
            out.append(f"{int(v):X}")
        elif code in "bhi":
            out.append(f"{int(v):+d}")
        elif code == "f":
            out.append(struct.pack(">f", float(v)).hex().upper())
        elif code == "s":
            text = str(v)
            out.append(f"{len(text):X} {text}")
        elif code == "t":
            out.append(str(v))
        else:
            raise ValueError(f"unknown CoLa argument code {code!r}")
    return " ".join(out).encode("ascii")


def encode_args_b(args: Sequence[Arg]) -> bytes:
    out = bytearray()
    for code, v in args:
        if code in _WIDTH:
            out += struct.pack(">" + code, float(v) if code == "f" else int(v))
        elif code == "s":
            raw = str(v).encode("ascii")
            out += struct.pack(">H", len(raw)) + raw
        elif code == "t":
            out += str(v).encode("ascii")
        else:
            raise ValueError(f"unknown CoLa argument code {code!r}")
    return bytes(out)


def command(method: str, name: str, args: Sequence[Arg] = (), binary: bool = False) -> bytes:
    """A framed telegram, e.g. command("sMN", "SetAccessMode", [("B", 3), ("I", 0xF4724744)])."""
    head = f"{method} {name}".encode("ascii")
    if args:
        body = encode_args_b(args) if binary else encode_args_a(args)
        head += b" " + body
    return frame(head, binary)


@dataclass(frozen=True)
class Reply:
    """A decoded non-scan telegram: method ("sAN", "sRA", "sFA", ...), name, and the rest
    (bytes for CoLa-B, list of tokens for CoLa-A)."""

    method: str
    name: str
    rest: bytes | list[str]
    binary: bool

    def ints(self, fmt: str = "") -> list[int]:
        """Leading numbers: CoLa-A tokens, or CoLa-B fields of the given struct codes."""
        if self.binary:
            assert isinstance(self.rest, bytes)
            size = struct.calcsize(">" + fmt)
            if len(self.rest) < size:
                raise ColaError(f"{self.method} {self.name}: expected {size} bytes, got {len(self.rest)}")
            return list(struct.unpack_from(">" + fmt, self.rest))
        assert isinstance(self.rest, list)
        n = len(fmt) if fmt else len(self.rest)
        if len(self.rest) < n:
            raise ColaError(f"{self.method} {self.name}: expected {n} values, got {len(self.rest)}")
        return [parse_int(t) for t in self.rest[:n]]

    def strings(self) -> list[str]:
        """Length-prefixed strings (e.g. DeviceIdent's name and version); stops at the first misfit."""
        out: list[str] = []
        if self.binary:
            assert isinstance(self.rest, bytes)
            o = 0
            while o + 2 <= len(self.rest):
                (n,) = struct.unpack_from(">H", self.rest, o)
                if o + 2 + n > len(self.rest):
                    break
                out.append(self.rest[o + 2 : o + 2 + n].decode("latin-1"))
                o += 2 + n
            return out
        assert isinstance(self.rest, list)
        toks, i = self.rest, 0
        while i < len(toks):
            try:
                n = parse_int(toks[i])
            except ColaError:
                break
            parts: list[str] = []
            i += 1
            while i < len(toks) and sum(len(x) for x in parts) + max(0, len(parts) - 1) < n:
                parts.append(toks[i])
                i += 1
            out.append(" ".join(parts))
        return out

    def text(self) -> str:
        if self.binary:
            assert isinstance(self.rest, bytes)
            return self.rest.decode("latin-1")
        return " ".join(self.rest)


def split_head(payload: bytes) -> tuple[str, str, bytes]:
    """("sSN", "LMDscandata", rest) of any telegram payload."""
    sp1 = payload.find(b" ")
    if sp1 < 0:
        return payload.decode("latin-1"), "", b""
    sp2 = payload.find(b" ", sp1 + 1)
    if sp2 < 0:
        return payload[:sp1].decode("latin-1"), payload[sp1 + 1 :].decode("latin-1"), b""
    return payload[:sp1].decode("latin-1"), payload[sp1 + 1 : sp2].decode("latin-1"), payload[sp2 + 1 :]


def parse_reply(payload: bytes, binary: bool) -> Reply:
    method, name, rest = split_head(payload)
    if binary:
        return Reply(method, name, rest, True)
    return Reply(method, name, rest.decode("latin-1").split(), False)


def parse_int(tok: str) -> int:
    """A CoLa-A number: hex unless it carries a sign (then decimal)."""
    try:
        if tok[:1] in "+-":
            return int(tok, 10)
        return int(tok, 16)
    except (ValueError, IndexError):
        raise ColaError(f"bad number {tok!r}") from None


def _signed(v: int, bits: int) -> int:
    return v - (1 << bits) if v >= 1 << (bits - 1) else v


# ---------------------------------------------------------------- LMDscandata


@dataclass
class Channel:
    name: str  # DIST1, DIST2, RSSI1, ...
    scale: float
    offset: float
    start_angle: int  # 1/10000 deg, SICK convention
    step: int  # 1/10000 deg
    values: np.ndarray  # raw counts (uint16 or uint8)
    bits: int = 16

    @property
    def angle_min(self) -> float:
        """Radians, this project's sensor frame (0 straight ahead, counter-clockwise)."""
        return math.radians(self.start_angle / 10000.0 - 90.0)

    @property
    def angle_increment(self) -> float:
        return math.radians(self.step / 10000.0)


@dataclass
class ScanTelegram:
    version: int = 1
    device_number: int = 1
    serial_number: int = 0
    device_status: tuple[int, int] = (0, 0)
    telegram_counter: int = 0
    scan_counter: int = 0
    time_since_startup_us: int = 0
    time_of_transmission_us: int = 0
    inputs: tuple[int, int] = (0, 0)
    outputs: tuple[int, int] = (0, 0)
    reserved: int = 0  # layer angle on multi-layer devices
    scan_frequency: int = 5000  # 1/100 Hz
    measurement_frequency: int = 360  # 100 Hz units
    encoders: list[tuple[int, int]] = field(default_factory=list)  # (position, speed)
    channels16: list[Channel] = field(default_factory=list)
    channels8: list[Channel] = field(default_factory=list)
    position: tuple[float, ...] | None = None
    device_name: str | None = None
    comment: str | None = None
    timestamp: tuple[int, int, int, int, int, int, int] | None = None  # y, mo, d, h, mi, s, us
    event: tuple[str, int, int, int] | None = None
    trailer_ok: bool = True  # False if optional blocks after the channels could not be read

    def channel(self, name: str) -> Channel | None:
        for c in (*self.channels16, *self.channels8):
            if c.name == name:
                return c
        return None

    @property
    def dist1(self) -> Channel:
        c = self.channel("DIST1")
        if c is None:
            raise ColaError("LMDscandata without DIST1 channel")
        return c

    @property
    def rssi1(self) -> Channel | None:
        return self.channel("RSSI1")

    @property
    def scan_frequency_hz(self) -> float:
        return self.scan_frequency / 100.0

    @property
    def status_text(self) -> str:
        code = self.device_status[1] | (self.device_status[0] << 8)
        return DEVICE_STATUS_TEXT.get(code, f"status {self.device_status[0]} {self.device_status[1]}")

    def ranges_m(self) -> np.ndarray:
        """DIST1 as float32 metres, NaN where the sensor reported 0 (no return)."""
        c = self.dist1
        raw = c.values
        # In float64, rounded once to float32: the closest float32 to what the sensor meant.
        r = ((raw * float(c.scale) + float(c.offset)) / 1000.0).astype(np.float32)
        r[raw == 0] = np.nan
        return r

    def intensities(self) -> np.ndarray | None:
        c = self.rssi1
        if c is None:
            return None
        return (c.values.astype(np.float32) * np.float32(c.scale) + np.float32(c.offset)).astype(np.float32)


def is_scandata(payload: bytes) -> bool:
    return payload.startswith(b"sSN LMDscandata ") or payload.startswith(b"sRA LMDscandata ")


def decode_scandata(payload: bytes, binary: bool) -> ScanTelegram:
    """Decode an LMDscandata payload (without framing). Raises ColaError if damaged."""
    try:
        return _decode_b(payload) if binary else _decode_a(payload)
    except (struct.error, IndexError, ValueError, UnicodeDecodeError) as e:
        if isinstance(e, ColaError):
            raise
        raise ColaError(f"LMDscandata: {e}") from None


_HEAD_B = struct.Struct(">HHIBBHHIIBBBBhIIH")


def _decode_b(p: bytes) -> ScanTelegram:
    if not is_scandata(p):
        raise ColaError("not an LMDscandata telegram")
    o = 16
    f = _HEAD_B.unpack_from(p, o)
    o += _HEAD_B.size
    t = ScanTelegram(
        version=f[0], device_number=f[1], serial_number=f[2], device_status=(f[3], f[4]),
        telegram_counter=f[5], scan_counter=f[6], time_since_startup_us=f[7],
        time_of_transmission_us=f[8], inputs=(f[9], f[10]), outputs=(f[11], f[12]),
        reserved=f[13], scan_frequency=f[14], measurement_frequency=f[15],
    )
    n_enc = f[16]
    if n_enc > 16:
        raise ColaError(f"LMDscandata: implausible encoder count {n_enc}")
    for _ in range(n_enc):
        t.encoders.append(struct.unpack_from(">Ih", p, o))
        o += 6
    for bits in (16, 8):
        (n,) = struct.unpack_from(">H", p, o)
        o += 2
        if n > 16:
            raise ColaError(f"LMDscandata: implausible {bits}-bit channel count {n}")
        for _ in range(n):
            name = p[o : o + 5].decode("ascii")
            scale, offset, start, step, count = struct.unpack_from(">ffiHH", p, o + 5)
            o += 21
            width = bits // 8
            end = o + count * width
            if end > len(p):
                raise ColaError(f"LMDscandata: {name} needs {count} values, telegram cut short")
            values = np.frombuffer(p, dtype=">u2" if bits == 16 else np.uint8, count=count, offset=o)
            o = end
            ch = Channel(name, scale, offset, start, step, values.astype(np.uint16 if bits == 16 else np.uint8), bits)
            (t.channels16 if bits == 16 else t.channels8).append(ch)
    t.trailer_ok = _decode_trailer_b(p, o, t)
    if t.channel("DIST1") is None:
        raise ColaError("LMDscandata without DIST1 channel")
    return t


def _decode_trailer_b(p: bytes, o: int, t: ScanTelegram) -> bool:
    # Optional blocks: rarely used and documented loosely across device families,
    # so a surprise here is noted but does not throw away an intact scan.
    try:
        (flag,) = struct.unpack_from(">H", p, o)
        o += 2
        if flag:
            vals = struct.unpack_from(">ffffffB", p, o)
            t.position = tuple(vals)
            o += 25
        (flag,) = struct.unpack_from(">H", p, o)
        o += 2
        if flag:
            (n,) = struct.unpack_from(">H", p, o)
            t.device_name = p[o + 2 : o + 2 + n].decode("latin-1")
            o += 2 + n
        (flag,) = struct.unpack_from(">H", p, o)
        o += 2
        if flag:
            (n,) = struct.unpack_from(">H", p, o)
            t.comment = p[o + 2 : o + 2 + n].decode("latin-1")
            o += 2 + n
        (flag,) = struct.unpack_from(">H", p, o)
        o += 2
        if flag:
            t.timestamp = struct.unpack_from(">HBBBBBI", p, o)
            o += 11
        (flag,) = struct.unpack_from(">H", p, o)
        o += 2
        if flag:
            kind = p[o : o + 4].decode("latin-1")
            pos, when, angle = struct.unpack_from(">IIi", p, o + 4)
            t.event = (kind, pos, when, angle)
            o += 16
        return True
    except (struct.error, UnicodeDecodeError):
        return False


def _decode_a(p: bytes) -> ScanTelegram:
    if not is_scandata(p):
        raise ColaError("not an LMDscandata telegram")
    tok = p.decode("ascii").split()
    i = 2

    def nxt() -> str:
        nonlocal i
        if i >= len(tok):
            raise ColaError("LMDscandata cut short")
        i += 1
        return tok[i - 1]

    def num() -> int:
        return parse_int(nxt())

    t = ScanTelegram()
    t.version, t.device_number, t.serial_number = num(), num(), num()
    t.device_status = (num(), num())
    t.telegram_counter, t.scan_counter = num(), num()
    t.time_since_startup_us, t.time_of_transmission_us = num(), num()
    t.inputs = (num(), num())
    t.outputs = (num(), num())
    t.reserved = _signed(num() & 0xFFFF, 16)
    t.scan_frequency, t.measurement_frequency = num(), num()
    n_enc = num()
    if n_enc > 16:
        raise ColaError(f"LMDscandata: implausible encoder count {n_enc}")
    for _ in range(n_enc):
        pos = num()
        t.encoders.append((pos, _signed(num() & 0xFFFF, 16)))
    for bits in (16, 8):
        n = num()
        if n > 16:
            raise ColaError(f"LMDscandata: implausible {bits}-bit channel count {n}")
        for _ in range(n):
            name = nxt()
            scale = _hex_float(nxt())
            offset = _hex_float(nxt())
            start = _signed(num() & 0xFFFFFFFF, 32)
            step, count = num(), num()
            if i + count > len(tok):
                raise ColaError(f"LMDscandata: {name} needs {count} values, telegram cut short")
            try:
                vals = [int(x, 16) for x in tok[i : i + count]]
            except ValueError:
                raise ColaError(f"LMDscandata: {name}: bad value") from None
            i += count
            arr = np.array(vals, dtype=np.uint16 if bits == 16 else np.uint8)
            (t.channels16 if bits == 16 else t.channels8).append(Channel(name, scale, offset, start, step, arr, bits))
    try:
        if num():
            t.position = tuple(_hex_float(nxt()) for _ in range(6)) + (float(num()),)
        if num():
            t.device_name = _string_a(tok, nxt)
        if num():
            t.comment = _string_a(tok, nxt)
        if num():
            t.timestamp = tuple(num() for _ in range(7))
        if num():
            t.event = (nxt(), num(), num(), _signed(num() & 0xFFFFFFFF, 32))
        t.trailer_ok = True
    except ColaError:
        t.trailer_ok = False
    if t.channel("DIST1") is None:
        raise ColaError("LMDscandata without DIST1 channel")
    return t


def _string_a(tok: list[str], nxt) -> str:
    n = parse_int(nxt())
    parts: list[str] = []
    while sum(len(x) for x in parts) + max(0, len(parts) - 1) < n:
        parts.append(nxt())
    return " ".join(parts)


def _hex_float(tok: str) -> float:
    if tok[:1] in "+-" or "." in tok:
        return float(tok)
    try:
        return struct.unpack(">f", int(tok, 16).to_bytes(4, "big"))[0]
    except (ValueError, OverflowError):
        raise ColaError(f"bad float {tok!r}") from None


def encode_scandata(t: ScanTelegram, binary: bool, method: str = "sSN") -> bytes:
    """The payload of an LMDscandata telegram (fake sensors, tests); frame with frame()."""
    args: list[Arg] = [
        ("H", t.version), ("H", t.device_number), ("I", t.serial_number),
        ("B", t.device_status[0]), ("B", t.device_status[1]),
        ("H", t.telegram_counter & 0xFFFF), ("H", t.scan_counter & 0xFFFF),
        ("I", t.time_since_startup_us & 0xFFFFFFFF), ("I", t.time_of_transmission_us & 0xFFFFFFFF),
        ("B", t.inputs[0]), ("B", t.inputs[1]), ("B", t.outputs[0]), ("B", t.outputs[1]),
        ("h" if binary else "H", t.reserved if binary else t.reserved & 0xFFFF),
        ("I", t.scan_frequency), ("I", t.measurement_frequency), ("H", len(t.encoders)),
    ]
    for pos, speed in t.encoders:
        args += [("I", pos), ("h" if binary else "H", speed if binary else speed & 0xFFFF)]
    head = f"{method} LMDscandata ".encode("ascii")
    if binary:
        out = bytearray(head + encode_args_b(args))
        for chans, dt in ((t.channels16, ">u2"), (t.channels8, np.uint8)):
            out += struct.pack(">H", len(chans))
            for c in chans:
                out += c.name.encode("ascii")[:5].ljust(5, b" ")
                out += struct.pack(">ffiHH", c.scale, c.offset, c.start_angle, c.step, len(c.values))
                out += np.asarray(c.values).astype(dt).tobytes()
        out += _trailer(t, True)
        return bytes(out)
    parts = [head + encode_args_a(args)]
    for chans in (t.channels16, t.channels8):
        parts.append(f"{len(chans):X}".encode())
        for c in chans:
            parts.append(encode_args_a([
                ("t", c.name), ("f", c.scale), ("f", c.offset), ("I", c.start_angle & 0xFFFFFFFF),
                ("I", c.step), ("I", len(c.values)),
            ]))
            if len(c.values):
                parts.append(" ".join(f"{int(v):X}" for v in np.asarray(c.values)).encode())
    parts.append(_trailer(t, False))
    return b" ".join(parts)


def _trailer(t: ScanTelegram, binary: bool) -> bytes:
    args: list[Arg] = []
    if t.position is not None:
        args += [("H", 1)] + [("f", v) for v in t.position[:6]] + [("B", int(t.position[6]) if len(t.position) > 6 else 0)]
    else:
        args.append(("H", 0))
    for text in (t.device_name, t.comment):
        args += [("H", 1), ("s", text)] if text is not None else [("H", 0)]
    if t.timestamp is not None:
        y, mo, d, h, mi, s, us = t.timestamp
        args += [("H", 1), ("H", y), ("B", mo), ("B", d), ("B", h), ("B", mi), ("B", s), ("I", us)]
    else:
        args.append(("H", 0))
    if t.event is not None:
        kind, pos, when, angle = t.event
        args += [("H", 1), ("t", kind[:4].ljust(4)), ("I", pos), ("I", when),
                 ("i" if binary else "I", angle if binary else angle & 0xFFFFFFFF)]
    else:
        args.append(("H", 0))
    return encode_args_b(args) if binary else encode_args_a(args)
