"""`peopleflow export CAPTURE --out DIR`: rewrite tracks.csv, events.csv, detections.csv from a capture.

CAPTURE is an MCAP file or a capture folder (capture.mcap, capture-0001.mcap,
... read in order). The rows are exactly those the recorder writes live, from
the capture's tracks, event and detections messages (io/csv_outputs.py). The
`sx_m,sy_m` columns of a mobile reference sensor are added when the site file
attached to the capture says the reference is mobile (or with `--mobile`).
A damaged capture is read up to the damage (reported on stderr).

Exit status 0; 2 when CAPTURE is missing or not MCAP.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from ..config import SiteError, parse_site
from ..errors import check_writable_dir
from ..io.capture import CaptureError, CaptureReader, CaptureStats, capture_files, read_capture
from ..io.csv_outputs import TABLES, CsvOutputs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("capture", type=Path, help="an MCAP capture file or a capture folder")
    p.add_argument("--out", type=Path, required=True, help="folder for the CSV files")
    p.add_argument("--mobile", action=argparse.BooleanOptionalAction, default=None,
                   help="add sx_m,sy_m (default: from the site file attached to the capture)")


def attached_site_mobile(files: list[Path]) -> bool | None:
    """Whether the reference sensor of the site attached to the capture is mobile (None: no site attached)."""
    for f in files[:1]:
        for kind, rec in CaptureReader(f).records():
            if kind == "attachment" and rec.name == "site.toml":
                try:
                    site = parse_site(tomllib.loads(bytes(rec.data).decode("utf-8")), None, check_files=False)
                except (SiteError, tomllib.TOMLDecodeError, UnicodeDecodeError):
                    return None
                return site.reference.mobile
            if kind == "message":
                break  # attachments come first in the recorder's files
    return None


def main(args: argparse.Namespace) -> int:
    src: Path = args.capture
    try:
        files = capture_files(src)
    except FileNotFoundError:
        print(f"peopleflow export: {src}: no such capture", file=sys.stderr)
        return 2
    if not files:
        print(f"peopleflow export: {src}: no .mcap files in that folder", file=sys.stderr)
        return 2
    check_writable_dir(args.out)
    try:
        mobile = args.mobile
        if mobile is None:
            mobile = bool(attached_site_mobile(files))
        stats = CaptureStats()
        bad = 0
        with CsvOutputs(args.out, mobile=mobile) as out:
            for topic, msg, _log in read_capture(src, kinds=tuple(TABLES), stats=stats):
                try:
                    out.write(msg)
                except (KeyError, TypeError, ValueError) as e:
                    bad += 1
                    if bad <= 10:
                        print(f"{topic}: {msg.get('kind')} message seq {msg.get('seq')}: unusable ({type(e).__name__}: {e})",
                              file=sys.stderr)
            rows = dict(out.rows)
    except CaptureError as e:
        print(f"peopleflow export: {e}", file=sys.stderr)
        return 2
    print(f"{src}: {stats.messages} messages in {stats.files} file(s) -> {args.out}: "
          f"tracks.csv {rows.get('tracks', 0)} rows, events.csv {rows.get('event', 0)}, "
          f"detections.csv {rows.get('detections', 0)}"
          + (f"; {stats.bad + bad} unusable messages skipped" if stats.bad + bad else ""))
    return 0
