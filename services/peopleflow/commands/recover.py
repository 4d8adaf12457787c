"""`peopleflow recover FILE [--out FIXED]`: a truncated MCAP capture -> a valid indexed one.

A recorder killed by SIGKILL or a power loss leaves its current file without a
summary and maybe with a cut final chunk; the mcap library cannot read such a
file. This stream-reads it record by record and rewrites every message up to
the damage into a valid, indexed file, then prints how many were saved.

- `--out FIXED`: write the recovered file there; FILE is left as it is.
- without `--out`: FILE is repaired in place and the original kept beside it
  as FILE.damaged (so `peopleflow export DIR` then reads the repaired set).
  A FILE that is already valid and indexed is left alone.
- FILE may be a capture folder: each damaged file of the set is repaired in place.

Exit status 0 when recovered (or nothing needed), 2 when FILE is missing or not MCAP.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..io.capture import CaptureError, capture_files
from ..io.recover import RecoverResult, is_indexed, recover, recover_in_place


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="the MCAP capture (or a capture folder)")
    p.add_argument("--out", type=Path, help="write the recovered file here (default: repair in place, keep FILE.damaged)")


def _say(res: RecoverResult) -> None:
    how = f"cut short ({res.error})" if res.truncated else "complete data section"
    if res.corrupt_chunks:
        how += f", {res.corrupt_chunks} corrupt chunk(s) skipped"
    print(f"{res.source}: saved {res.messages} messages on {res.channels} channels -> {res.out} [{how}]")


def main(args: argparse.Namespace) -> int:
    src: Path = args.file
    if not src.exists():
        print(f"peopleflow recover: {src}: no such file", file=sys.stderr)
        return 2
    try:
        if src.is_dir():
            if args.out:
                print(f"peopleflow recover: {src}: --out takes a single file, not a folder", file=sys.stderr)
                return 2
            files = capture_files(src)
            if not files:
                print(f"peopleflow recover: {src}: no .mcap files in that folder", file=sys.stderr)
                return 2
            for f in files:
                if is_indexed(f):
                    print(f"{f}: valid and indexed, nothing to recover")
                else:
                    _say(recover_in_place(f))
            return 0
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            _say(recover(src, args.out))
            return 0
        if is_indexed(src):
            print(f"{src}: valid and indexed, nothing to recover")
            return 0
        _say(recover_in_place(src))
        return 0
    except CaptureError as e:
        print(f"peopleflow recover: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        print(f"peopleflow recover: {src}: {e}", file=sys.stderr)
        return 2
