"""Hokuyo UTM-30LX text logs, interfaces.md section 1.

- raw:          `time TIMESTAMP R1 ... RN`, readings in METRES (floats),
- preprocessed: `TIMESTAMP R1 ... RN`, readings in integer MILLIMETRES.
Whitespace separated, N = 721 by default. 0 and the sensor's error codes
(values below its minimum distance, 20 mm) mean no return -> NaN.

`units`: "auto" (the model default) takes the unit from the line form; "mm" or
"m" force it for every line (for logs whose converter did otherwise).
"""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .records import ReadStats, Scan
from .textlog import Report, ScanGate, open_text
from .timestamps import parse_stamp_ns

DEFAULT_BEAMS = 721
DEFAULT_ANGLE_MIN = math.radians(-90.0)
DEFAULT_ANGLE_INCREMENT = math.radians(0.25)
MIN_RANGE_M = 0.02  # UTM-30LX: readings below this are error codes, not distances

warnings.filterwarnings(
    "ignore", message="string or file could not be read to its end", category=DeprecationWarning
)


class _CountError(ValueError):
    def __init__(self, got: int, form: str) -> None:
        super().__init__(got)
        self.got = got
        self.form = form


def _field_problem(fields: list[str], first: int, integers: bool) -> str:
    for i, t in enumerate(fields):
        num = first + i
        low = t.lower()
        if "nan" in low:
            return f"NaN in field {num}"
        if "inf" in low:
            return f"infinite value in field {num}"
        try:
            v = int(t) if integers else float(t)
        except ValueError:
            kind = "an integer (millimetres)" if integers else "a number"
            return f"field {num} is not {kind}: {t[:20]!r}"
        if v < 0:
            return f"negative range in field {num}: {t!r}"
    return "unreadable ranges"


def parse_hokuyo_line(line: str, beams: int, units: str = "auto") -> tuple[int, np.ndarray, str]:
    """One line -> (stamp_ns, ranges in metres float32, form "raw"|"pre"). Raises ValueError."""
    s = line.strip()
    if s.startswith("time") and len(s) > 4 and s[4].isspace():
        form, lead, body = "raw", 2, s[5:].lstrip()
    else:
        form, lead, body = "pre", 1, s
    parts = body.split(None, 1)
    if len(parts) < 2:
        raise _CountError(lead - 1 + len(parts), form)
    stamp_text, tail = parts
    if len(stamp_text) == 10 and stamp_text[4] == "-" and stamp_text[7] == "-":
        # "YYYY-MM-DD HH:MM:SS.fff": a converter used the SICK CSV's space form; accept it
        more = tail.split(None, 1)
        if len(more) < 2:
            raise _CountError(lead + len(more), form)
        stamp_text, tail = f"{stamp_text}T{more[0]}", more[1]
    unit = ("m" if form == "raw" else "mm") if units == "auto" else units
    integers = unit == "mm"
    try:
        if integers:
            values = np.fromstring(tail, dtype=np.int64, sep=" ")
        else:  # loadtxt's C parser reads floats in about half the time of fromstring's
            values = np.loadtxt(io.StringIO(tail), dtype=np.float64, comments=None, ndmin=1)
    except ValueError:
        values = None
    if values is None or len(values) != beams:
        fields = tail.split()
        if len(fields) != beams:
            raise _CountError(lead + len(fields), form)
        raise ValueError(_field_problem(fields, lead + 1, integers))
    try:
        stamp = parse_stamp_ns(stamp_text)
    except ValueError:
        raise ValueError(f"bad time stamp {stamp_text[:40]!r}") from None
    if not integers:
        finite = np.isfinite(values)
        if not finite.all():
            i = int(np.argmin(finite))
            what = "NaN" if np.isnan(values[i]) else "infinite value"
            raise ValueError(f"{what} in field {lead + 1 + i}")
    if values.min() < 0:
        i = int(np.argmax(values < 0))
        raise ValueError(f"negative range in field {lead + 1 + i}: {values[i]}")
    if integers:
        ranges = values.astype(np.float32)
        ranges /= np.float32(1000.0)
        ranges[values < MIN_RANGE_M * 1000] = np.nan
    else:
        ranges = values.astype(np.float32)
        ranges[values < MIN_RANGE_M] = np.nan
    return stamp, ranges, form


def read_hokuyo_text(
    path: str | Path,
    beams: int = DEFAULT_BEAMS,
    angle_min: float = DEFAULT_ANGLE_MIN,
    angle_increment: float = DEFAULT_ANGLE_INCREMENT,
    range_max: float = 30.0,
    units: str = "auto",
    report: Report | None = None,
    stats: ReadStats | None = None,
    label: str | None = None,
) -> Iterator[Scan]:
    """Stream the scans of a Hokuyo text log, time-ordered (see module doc).

    Bad lines are skipped, counted in `stats.bad` and reported through
    `report("<path>:<line>: <what>")`.
    """
    if units not in ("auto", "m", "mm"):
        raise ValueError(f"units {units!r}: expected auto, m or mm")
    gate = ScanGate(label if label is not None else str(path), report, stats)
    st = gate.stats
    expected = {"raw": 2 + beams, "pre": 1 + beams}
    with open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            st.lines += 1
            if not line.strip():
                st.empty += 1
                continue
            try:
                stamp, ranges, _form = parse_hokuyo_line(line, beams, units)
            except _CountError as e:
                gate.bad(lineno, f"expected {expected[e.form]} fields, got {e.got}")
                continue
            except ValueError as e:
                gate.bad(lineno, str(e))
                continue
            scan = Scan(
                stamp_ns=stamp,
                angle_min=angle_min,
                angle_increment=angle_increment,
                ranges=ranges,
                range_max=range_max,
                range_min=MIN_RANGE_M,
                line=lineno,
            )
            if gate.accept(scan):
                yield scan
