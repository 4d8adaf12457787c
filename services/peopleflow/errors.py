"""The errors a user can cause, apart from the bugs that are ours.

A `UserError` is expected: a missing file, a bad site file, a log that cannot be
read, an output folder that cannot be written. Its str() is one line naming the
file (and line, or table and key) and what to do; commands print it and exit 2,
services print it and exit `EXIT_USER_ERROR`, never with a traceback. Anything
else is a bug: printed with its traceback once and a pointer to report it.
"""

from __future__ import annotations

import os
import sys
import tempfile
import traceback
from pathlib import Path

EXIT_USER_ERROR = 2
REPORT_BUGS = "this is a bug in peopleflow: please report it with the lines above (https://github.com/peopleflow/peopleflow/issues)"


class UserError(Exception):
    """A mistake in what the user gave us; str() is the one line to show."""


def print_bug(prog: str, exc: BaseException, seen_file: Path | None = None) -> None:
    """An unexpected exception: its traceback and where to report it, on stderr.

    With `seen_file`, a traceback identical to the one kept there is shown as one line
    only: a service that crashes the same way after each restart repeats nothing."""
    text = "".join(traceback.format_exception(exc))
    if seen_file is not None:
        try:
            if seen_file.read_text(encoding="utf-8") == text:
                print(f"{prog}: crashed again the same way: {type(exc).__name__}: {exc} "
                      f"(traceback in {seen_file})", file=sys.stderr, flush=True)
                return
        except OSError:
            pass
        try:
            seen_file.parent.mkdir(parents=True, exist_ok=True)
            seen_file.write_text(text, encoding="utf-8")
        except OSError:
            seen_file = None
    print(text.rstrip("\n"), file=sys.stderr)
    print(f"{prog}: {REPORT_BUGS}", file=sys.stderr, flush=True)


def check_writable_dir(path: Path, what: str = "--out") -> Path:
    """`path` is (or can be made) a folder we may write into; checked before any work.

    Creates the folder. Raises UserError naming it when it is a file, or cannot be
    created or written (read-only file system, permissions)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{what} {p}: is a file, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{what} {p}: a file is in the way of this folder") from None
    except OSError as e:
        raise UserError(f"{what} {p}: cannot create this folder: {e.strerror or e}") from None
    _probe(p, what, p)
    return p


def check_writable_file(path: Path, what: str = "--out") -> Path:
    """`path` names a file we may create or replace (its folder is made if need be)."""
    p = Path(path)
    if p.is_dir() or str(path).endswith(os.sep):
        raise UserError(f"{what} {p}: is a folder; name the file to write (e.g. {p / 'calibration.json'})")
    if p.exists() and not os.access(p, os.W_OK):
        raise UserError(f"{what} {p}: not writable")
    check_writable_dir(p.parent if str(p.parent) else Path("."), what=f"{what} {p}: its folder")
    return p


def _probe(folder: Path, what: str, shown: Path) -> None:
    # os.access says yes on a read-only mount for root; only a real write tells.
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".peopleflow-write-test-"):
            pass
    except OSError as e:
        raise UserError(f"{what} {shown}: cannot write here: {e.strerror or e}") from None
