"""Log time stamps -> integer epoch nanoseconds.

The contract (interfaces.md section 1) allows two forms in the text logs:
integer epoch milliseconds (`1375192800041`) and ISO-8601 date-times with
milliseconds (`2013-07-30T14:00:00.041`, a space may stand for the `T`, an
optional `Z` / `+02:00` / `+0200` suffix; no suffix = UTC).

Replay must parse thousands of lines per second, so this is parsed by hand:
`datetime.fromisoformat`/dateutil are several times slower, and the date part
repeats on every line of a log, so its day offset is cached.
"""

from __future__ import annotations

import datetime as _dt
import math

_NS_PER_S = 1_000_000_000
_NS_PER_DAY = 86_400 * _NS_PER_S
_EPOCH_ORDINAL = _dt.date(1970, 1, 1).toordinal()
_DAY_CACHE: dict[str, int] = {}


def _digits(s: str) -> bool:
    # str.isdigit() alone accepts non-ASCII digits such as '²' that int() refuses
    return s.isascii() and s.isdigit()


def _day_ns(date: str) -> int:
    ns = _DAY_CACHE.get(date)
    if ns is None:
        if len(date) != 10 or date[4] != "-" or date[7] != "-":
            raise ValueError(f"bad date {date!r}")
        y, m, d = date[0:4], date[5:7], date[8:10]
        if not (_digits(y) and _digits(m) and _digits(d)):
            raise ValueError(f"bad date {date!r}")
        ns = (_dt.date(int(y), int(m), int(d)).toordinal() - _EPOCH_ORDINAL) * _NS_PER_DAY
        if len(_DAY_CACHE) > 10_000:  # a log spans a few days; bound it anyway
            _DAY_CACHE.clear()
        _DAY_CACHE[date] = ns
    return ns


def _zone_ns(zone: str, text: str) -> int:
    """Offset of a zone suffix in ns (what to SUBTRACT from local time to get UTC)."""
    if zone in ("", "Z", "z"):
        return 0
    sign = zone[0]
    body = zone[1:].replace(":", "")
    if sign not in "+-" or len(body) not in (2, 4) or not _digits(body):
        raise ValueError(f"bad time zone in {text!r}")
    hours = int(body[:2])
    minutes = int(body[2:]) if len(body) == 4 else 0
    if hours > 23 or minutes > 59:
        raise ValueError(f"bad time zone in {text!r}")
    off = (hours * 3600 + minutes * 60) * _NS_PER_S
    return off if sign == "+" else -off


def parse_iso_ns(text: str) -> int:
    """`YYYY-MM-DD[T ]HH:MM:SS[.fff...][Z|+HH:MM|-HHMM]` -> epoch ns (no zone = UTC)."""
    if len(text) < 19 or text[10] not in "Tt ":
        raise ValueError(f"bad date-time {text!r}")
    day = _day_ns(text[:10])
    hh, mm, ss = text[11:13], text[14:16], text[17:19]
    if text[13] != ":" or text[16] != ":" or not (_digits(hh) and _digits(mm) and _digits(ss)):
        raise ValueError(f"bad time of day in {text!r}")
    h, m, s = int(hh), int(mm), int(ss)
    if h > 23 or m > 59 or s > 60:  # 60: a leap second, folded into the next second
        raise ValueError(f"bad time of day in {text!r}")
    rest = text[19:]
    frac_ns = 0
    if rest[:1] in (".", ","):
        i = 1
        while i < len(rest) and "0" <= rest[i] <= "9":
            i += 1
        frac = rest[1:i]
        if not frac:
            raise ValueError(f"bad fraction of a second in {text!r}")
        # keep nanosecond resolution; digits beyond 9 are below it
        frac_ns = int(frac[:9].ljust(9, "0"))
        rest = rest[i:]
    return day + (h * 3600 + m * 60 + s) * _NS_PER_S + frac_ns - _zone_ns(rest, text)


def parse_stamp_ns(text: str) -> int:
    """A log time stamp (epoch ms integer, optionally fractional, or ISO-8601) -> epoch ns.

    Raises ValueError naming the text when it is neither form.
    """
    if _digits(text):
        return int(text) * 1_000_000
    if len(text) > 10 and text[4] == "-":
        return parse_iso_ns(text)
    # fractional epoch milliseconds ("1375192800041.5"), as some converters write
    whole, dot, frac = text.partition(".")
    if dot and _digits(whole) and _digits(frac):
        return int(whole) * 1_000_000 + int(frac[:6].ljust(6, "0"))
    raise ValueError(f"bad time stamp {text!r}")


def seconds_to_ns(seconds: float | str) -> int:
    """Float seconds (CARMEN, ROS) -> ns, exact for decimal text such as '1031745824.658000'."""
    if isinstance(seconds, str):
        whole, dot, frac = seconds.strip().partition(".")
        neg = whole.startswith("-")
        w = whole[1:] if neg else whole
        if (w == "" or _digits(w)) and (not dot or frac == "" or _digits(frac)) and (w or frac):
            ns = int(w or "0") * _NS_PER_S + int(frac[:9].ljust(9, "0") if frac else "0")
            return -ns if neg else ns
        seconds = float(seconds)  # exponent forms such as '1e3'; raises ValueError on junk
    if not math.isfinite(seconds):
        raise ValueError(f"time stamp {seconds!r} is not finite")
    return round(seconds * _NS_PER_S)


def ns_to_iso(ns: int) -> str:
    """Epoch ns -> `YYYY-MM-DDTHH:MM:SS.fffZ` (for messages and tests)."""
    s, rem = divmod(ns, _NS_PER_S)
    t = _dt.datetime.fromtimestamp(s, tz=_dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{rem // 1_000_000:03d}Z"
