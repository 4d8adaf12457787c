"""The algorithms: pure modules, arrays in and arrays out, no bus, no files, no clock."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _numba_cache_dir() -> str:
    """numba caches a compiled kernel beside its source and recompiles it when that file
    changes, but not when a kernel it calls, in another file, changes (the tracker's calls
    the clustering's). A cache folder named after the sources of all our kernels can
    only ever serve kernels compiled from exactly those sources."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for path in sorted(here.glob("*.py")):
        text = path.read_bytes()
        if b"numba.njit" in text:
            h.update(path.name.encode() + b"\0" + text)
    return str(here / "__pycache__" / f"numba-{h.hexdigest()[:12]}")


os.environ.setdefault("NUMBA_CACHE_DIR", _numba_cache_dir())
