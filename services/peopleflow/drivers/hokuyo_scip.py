"""Hokuyo SCIP 2.0: command encoding, response framing and decoding. Pure: bytes in, data out.

A command is ASCII ending in LF ("MD0000108001000\\n"). A response is:

    echo of the command LF
    status (2 chars) + checksum char LF        ("00P", "99b" for scan data)
    data lines: payload + checksum char LF     (scan data: at most 64 payload chars)
    LF                                         (empty line ends the response)

Checksum of a line: (sum of its payload bytes & 0x3F) + 0x30. Info lines of VV/PP/II
read "NAME:value;C" and the checksum covers "NAME:value". Numbers are encoded 6 bits
per character (+0x30): 2 chars (12 bit, MS/GS), 3 chars (18 bit, MD/ME/GD), 4 chars
(24 bit, the millisecond time stamp, which wraps every 2**24 ms ~ 4.66 h). Scan values
run across line boundaries, so the data is joined after each line's checksum is checked.

Angles: step s points at (s - AFRT) * 2*pi / ARES, counter-clockwise from straight
ahead, which is this project's sensor frame. A distance below DMIN is an error code
(no return -> NaN); above DMAX too.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

TIMESTAMP_BITS = 24
TIMESTAMP_MODULUS_MS = 1 << TIMESTAMP_BITS
MAX_LINE = 64  # payload characters per scan data line
MAX_RESPONSE = 1 << 16  # bytes without an empty line: not SCIP, drop


class ScipError(ValueError):
    """A response that cannot be decoded (bad checksum, cut short, malformed)."""


def checksum(data: bytes) -> int:
    return (sum(data) & 0x3F) + 0x30


def encode_values(values: np.ndarray | list[int], chars: int) -> bytes:
    v = np.asarray(values, dtype=np.int64)
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * chars)):
        raise ValueError(f"value out of range for {chars}-character encoding")
    out = np.empty((v.size, chars), dtype=np.uint8)
    for k in range(chars):
        out[:, chars - 1 - k] = ((v >> (6 * k)) & 0x3F) + 0x30
    return out.tobytes()


def decode_values(data: bytes, chars: int) -> np.ndarray:
    if len(data) % chars:
        raise ScipError(f"{len(data)} data characters is not a multiple of {chars}")
    a = np.frombuffer(data, dtype=np.uint8).astype(np.int64) - 0x30
    if a.size and (a.min() < 0 or a.max() > 0x3F):
        raise ScipError("character outside the SCIP encoding range")
    a = a.reshape(-1, chars)
    out = np.zeros(a.shape[0], dtype=np.int64)
    for k in range(chars):
        out = (out << 6) | a[:, k]
    return out


def encode_int(v: int, chars: int) -> bytes:
    return encode_values([v], chars)


def decode_int(data: bytes) -> int:
    return int(decode_values(data, len(data))[0])


def data_lines(data: bytes) -> bytes:
    """Scan data split into lines of 64 characters, each with its checksum and LF."""
    out = bytearray()
    for i in range(0, len(data), MAX_LINE):
        chunk = data[i : i + MAX_LINE]
        out += chunk + bytes([checksum(chunk)]) + b"\n"
    return bytes(out)


def line_with_sum(payload: bytes) -> bytes:
    return payload + bytes([checksum(payload)]) + b"\n"


def status_line(status: str) -> bytes:
    return line_with_sum(status.encode("ascii"))


def info_line(name: str, value: str) -> bytes:
    body = f"{name}:{value}".encode("ascii")
    return body + b";" + bytes([checksum(body)]) + b"\n"


# ---------------------------------------------------------------- commands


def md_command(start: int, end: int, cluster: int = 1, interval: int = 0, count: int = 0,
               intensity: bool = False, two_char: bool = False, tag: str = "") -> bytes:
    """MD (3-char distances), ME (3-char distance + intensity) or MS (2-char) continuous scans.
    count 0 = until QT."""
    if intensity and two_char:
        raise ValueError("intensities need the 3-character encoding (ME)")
    cmd = "ME" if intensity else ("MS" if two_char else "MD")
    text = f"{cmd}{start:04d}{end:04d}{cluster:02d}{interval:01d}{count:02d}"
    if tag:
        text += ";" + tag[:16]
    return (text + "\n").encode("ascii")


def simple_command(name: str) -> bytes:
    return (name + "\n").encode("ascii")


# ---------------------------------------------------------------- responses


@dataclass
class Response:
    echo: str
    status: str  # "00", "99", ... ("" if the line is missing)
    lines: list[bytes]  # data lines, checksum char still attached
    status_ok: bool = True  # status checksum matched


class ScipFramer:
    """Splits a SCIP byte stream into responses (blocks ended by an empty line).

    CR is ignored (some firmwares send CR LF). A block whose first line is not an
    echo of something we sent is garbage: counted in `garbage_bytes`, skipped.
    """

    def __init__(self) -> None:
        self.buf = bytearray()
        self.garbage_bytes = 0

    def feed(self, data: bytes) -> None:
        if b"\r" in data:
            data = data.replace(b"\r", b"")
        self.buf += data

    def pending(self) -> int:
        return len(self.buf)

    def clear(self) -> None:
        self.buf.clear()

    def blocks(self) -> Iterator[list[bytes]]:
        buf = self.buf
        while True:
            i = buf.find(b"\n\n")
            if i < 0:
                if len(buf) > MAX_RESPONSE:
                    self.garbage_bytes += len(buf)
                    buf.clear()
                return
            block = bytes(buf[:i])
            del buf[: i + 2]
            # Leading LFs (e.g. after garbage or an extra empty line) separate nothing.
            stripped = block.lstrip(b"\n")
            if not stripped:
                continue
            yield stripped.split(b"\n")


def parse_response(lines: list[bytes]) -> Response:
    echo = lines[0].decode("latin-1")
    if len(lines) < 2:
        return Response(echo, "", [], False)
    st = lines[1]
    if len(st) == 3:
        return Response(echo, st[:2].decode("latin-1"), lines[2:], checksum(st[:2]) == st[2])
    # SCIP 1.1 devices answer "SCIP2.0" with a bare status digit; be lenient there.
    return Response(echo, st.decode("latin-1"), lines[2:], False)


def check_line(line: bytes) -> bytes:
    """Payload of a data line after checking its checksum character."""
    if len(line) < 2:
        raise ScipError(f"data line too short ({len(line)} bytes)")
    body, s = line[:-1], line[-1]
    if checksum(body) != s:
        raise ScipError("checksum error in data line")
    return body


def parse_info(lines: list[bytes]) -> dict[str, str]:
    """VV / PP / II data lines "NAME:value;C" -> {NAME: value}. Raises on a bad checksum."""
    out: dict[str, str] = {}
    for line in lines:
        if len(line) < 3 or line[-2:-1] != b";":
            raise ScipError(f"malformed info line {line!r}")
        body = line[:-2]
        if checksum(body) != line[-1]:
            # Older firmwares include the ';' in the sum; accept that variant too.
            if checksum(line[:-1]) != line[-1]:
                raise ScipError(f"checksum error in info line {line!r}")
        name, _, value = body.decode("latin-1").partition(":")
        out[name] = value
    return out


@dataclass(frozen=True)
class Params:
    """PP: the sensor's geometry. Angles follow from these, never from assumptions."""

    model: str = ""
    dmin: int = 23  # mm
    dmax: int = 60000
    ares: int = 1440  # steps per revolution
    amin: int = 0
    amax: int = 1080
    afrt: int = 540  # the step straight ahead
    scan_rpm: int = 2400

    @classmethod
    def from_info(cls, info: dict[str, str]) -> Params:
        def num(key: str, default: int) -> int:
            raw = info.get(key, "")
            digits = "".join(ch for ch in raw if ch.isdigit())
            return int(digits) if digits else default

        d = cls()
        return cls(
            model=info.get("MODL", ""), dmin=num("DMIN", d.dmin), dmax=num("DMAX", d.dmax),
            ares=num("ARES", d.ares), amin=num("AMIN", d.amin), amax=num("AMAX", d.amax),
            afrt=num("AFRT", d.afrt), scan_rpm=num("SCAN", d.scan_rpm),
        )

    def angle(self, step: float) -> float:
        return (step - self.afrt) * 2.0 * math.pi / self.ares

    @property
    def scan_time(self) -> float:
        return 60.0 / self.scan_rpm if self.scan_rpm else 0.0

    def info_lines(self) -> list[tuple[str, str]]:
        return [("MODL", self.model), ("DMIN", str(self.dmin)), ("DMAX", str(self.dmax)),
                ("ARES", str(self.ares)), ("AMIN", str(self.amin)), ("AMAX", str(self.amax)),
                ("AFRT", str(self.afrt)), ("SCAN", str(self.scan_rpm))]


@dataclass(frozen=True)
class ScanRequest:
    """What an MD/ME/MS echo says: command, step range, cluster count."""

    command: str
    start: int
    end: int
    cluster: int
    interval: int
    remaining: int

    @property
    def chars(self) -> int:
        return 2 if self.command in ("MS", "GS") else 3

    @property
    def intensity(self) -> bool:
        return self.command == "ME"

    @property
    def steps(self) -> int:
        c = max(1, self.cluster)
        return (self.end - self.start) // c + 1

    @property
    def prefix(self) -> str:
        """Echo without the remaining-scan count: identifies this request's scans."""
        return f"{self.command}{self.start:04d}{self.end:04d}{self.cluster:02d}{self.interval:01d}"


def parse_request(echo: str) -> ScanRequest | None:
    """MD/ME/MS echo "MD0000108001000[;tag]" -> ScanRequest (None if not a scan command)."""
    text = echo.split(";", 1)[0]
    if len(text) < 15 or text[:2] not in ("MD", "ME", "MS") or not text[2:15].isdigit():
        return None
    return ScanRequest(text[:2], int(text[2:6]), int(text[6:10]), int(text[10:12]), int(text[12]), int(text[13:15]))


@dataclass
class ScipScan:
    timestamp_ms: int  # device time stamp, 24 bits, wraps
    distances: np.ndarray  # raw mm (int64), error codes included
    intensities: np.ndarray | None


def decode_scan(resp: Response, req: ScanRequest) -> ScipScan:
    """Decode one "99" scan response. Raises ScipError if damaged or cut short."""
    if not resp.status_ok:
        raise ScipError("checksum error in status line")
    if len(resp.lines) < 1:
        raise ScipError("scan without time stamp")
    ts_body = check_line(resp.lines[0])
    if len(ts_body) != 4:
        raise ScipError(f"time stamp of {len(ts_body)} characters")
    data = b"".join(check_line(line) for line in resp.lines[1:])
    per_step = req.chars * (2 if req.intensity else 1)
    want = req.steps * per_step
    if len(data) != want:
        raise ScipError(f"scan data of {len(data)} characters, expected {want}")
    vals = decode_values(data, req.chars)
    if req.intensity:
        return ScipScan(decode_int(ts_body), vals[0::2], vals[1::2])
    return ScipScan(decode_int(ts_body), vals, None)


def encode_scan(req: ScanRequest, remaining: int, timestamp_ms: int, distances: np.ndarray,
                intensities: np.ndarray | None = None, status: str = "99") -> bytes:
    """A full scan response, as a sensor sends it (fake sensors, tests)."""
    echo = f"{req.prefix}{remaining:02d}".encode("ascii")
    d = np.asarray(distances, dtype=np.int64)
    if req.intensity:
        inten = np.zeros_like(d) if intensities is None else np.asarray(intensities, dtype=np.int64)
        both = np.empty(d.size * 2, dtype=np.int64)
        both[0::2], both[1::2] = d, inten
        payload = encode_values(both, req.chars)
    else:
        payload = encode_values(d, req.chars)
    ts = encode_int(timestamp_ms % TIMESTAMP_MODULUS_MS, 4)
    return echo + b"\n" + status_line(status) + line_with_sum(ts) + data_lines(payload) + b"\n"


def ranges_m(distances: np.ndarray, params: Params) -> np.ndarray:
    """Raw millimetres -> float32 metres with NaN for error codes (< DMIN) and > DMAX."""
    r = (distances / 1000.0).astype(np.float32)  # rounded once: the float32 closest to the mm value
    r[(distances < params.dmin) | (distances > params.dmax)] = np.nan
    return r
