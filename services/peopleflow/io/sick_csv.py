"""SICK LMS1xx CSV logs (the SICK engineering tool export), interfaces.md section 1.

One scan per line, `;`-separated:
- raw export:   TIMESTAMP;H2;...;H22;R1;...;RN   (1 + 21 + N fields)
- preprocessed: TIMESTAMP;R1;...;RN              (1 + N fields)
The readings are the LAST N fields (N = beams), integer millimetres, 0 = no
return (-> NaN). Both forms may be mixed in one file.

Speed: replay needs thousands of lines per second, so the readings are parsed
in one C call (`np.fromstring(..., sep=';')`, ~35 us for 1081 beams) and a line
is only taken apart field by field when that fails, to say which field is bad.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .records import ReadStats, Scan
from .textlog import Report, ScanGate, open_text
from .timestamps import parse_stamp_ns

RAW_HEADER_FIELDS = 21  # H2..H22 of the raw export
DEFAULT_BEAMS = 1081
DEFAULT_ANGLE_MIN = math.radians(-135.0)
DEFAULT_ANGLE_INCREMENT = math.radians(0.25)

# numpy < 2.3 warns (instead of raising) on unparsable text and returns what it read;
# the length check below catches that case, so the warning is noise.
warnings.filterwarnings(
    "ignore", message="string or file could not be read to its end", category=DeprecationWarning
)


def _field_problem(fields: list[str], first: int) -> str:
    """Say which reading field is not a non-negative integer (fields[i] is field first+i)."""
    for i, f in enumerate(fields):
        t = f.strip()
        if t.isascii() and t.isdigit():
            continue
        num = first + i
        if t.lower() in ("nan", "-nan", "+nan"):
            return f"NaN in field {num}"
        if not t:
            return f"empty field {num}"
        if t.startswith("-") and t[1:].isdigit():
            return f"negative range in field {num}: {t!r}"
        return f"field {num} is not an integer: {t[:20]!r}"
    return "unreadable ranges"


class _CountError(ValueError):
    def __init__(self, got: int) -> None:
        super().__init__(got)
        self.got = got


def parse_sick_line(line: str, beams: int) -> tuple[int, np.ndarray, str]:
    """One CSV line -> (stamp_ns, ranges in metres float32, form "raw"|"pre").

    Raises ValueError with the one-line reason (without file and line number).
    """
    s = line.strip()
    if s.endswith(";"):  # some exports end every line with the separator
        s = s[:-1]
    nfields = s.count(";") + 1
    lead = nfields - beams
    if lead == 1:
        form = "pre"
    elif lead == 1 + RAW_HEADER_FIELDS:
        form = "raw"
    else:
        raise _CountError(nfields)
    # one C call splits off the leading fields; the readings stay one string for fromstring
    parts = s.split(";", lead)
    tail = parts[lead]
    stamp_text = parts[0].strip().strip('"')  # spreadsheet exports may quote the date-time
    try:
        stamp = parse_stamp_ns(stamp_text)
    except ValueError:
        raise ValueError(f"bad time stamp {stamp_text[:40]!r}") from None
    try:
        mm = np.fromstring(tail, dtype=np.int64, sep=";")
    except ValueError:
        mm = None
    if mm is None or len(mm) != beams:
        raise ValueError(_field_problem(tail.split(";"), lead + 1))
    if mm.min() < 0:
        i = int(np.argmax(mm < 0))
        raise ValueError(f"negative range in field {lead + 1 + i}: {int(mm[i])}")
    ranges = mm.astype(np.float32)
    ranges /= np.float32(1000.0)
    ranges[mm == 0] = np.nan
    return stamp, ranges, form


def read_sick_csv(
    path: str | Path,
    beams: int = DEFAULT_BEAMS,
    angle_min: float = DEFAULT_ANGLE_MIN,
    angle_increment: float = DEFAULT_ANGLE_INCREMENT,
    range_max: float = 20.0,
    report: Report | None = None,
    stats: ReadStats | None = None,
    label: str | None = None,
) -> Iterator[Scan]:
    """Stream the scans of a SICK CSV log, time-ordered (see module doc).

    Bad lines are skipped, counted in `stats.bad` and reported through
    `report("<path>:<line>: <what>")`; `label` replaces the path in reports.
    """
    gate = ScanGate(label if label is not None else str(path), report, stats)
    st = gate.stats
    form = None  # the form of the last good line, to say what a bad line should have held
    raw_n, pre_n = 1 + RAW_HEADER_FIELDS + beams, 1 + beams
    seen_content = False
    with open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            st.lines += 1
            if not line.strip():
                st.empty += 1
                continue
            try:
                stamp, ranges, form_now = parse_sick_line(line, beams)
            except _CountError as e:
                if not seen_content and _looks_like_header(line):
                    seen_content = True
                    continue
                expected = {"raw": f"{raw_n}", "pre": f"{pre_n}"}.get(form, f"{raw_n} or {pre_n}")
                gate.bad(lineno, f"expected {expected} fields, got {e.got}")
                seen_content = True
                continue
            except ValueError as e:
                if not seen_content and _looks_like_header(line):
                    seen_content = True
                    continue
                gate.bad(lineno, str(e))
                seen_content = True
                continue
            seen_content = True
            form = form_now
            scan = Scan(
                stamp_ns=stamp,
                angle_min=angle_min,
                angle_increment=angle_increment,
                ranges=ranges,
                range_max=range_max,
                range_min=0.0,
                line=lineno,
            )
            if gate.accept(scan):
                yield scan


def _looks_like_header(line: str) -> bool:
    """A first line of column names (`TIMESTAMP;R1;...`) rather than a damaged scan."""
    first = line.strip().split(";", 1)[0].strip()
    return bool(first) and first[0].isalpha()
