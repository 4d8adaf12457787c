"""The algorithms: pure modules, arrays in and arrays out, no bus, no files, no clock."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _writable(folder: Path) -> bool:
    """Whether `folder` can be made and written: its nearest existing ancestor decides."""
    for p in (folder, *folder.parents):
        if p.exists():
            return p.is_dir() and os.access(p, os.W_OK | os.X_OK)
    return False


def _user_cache() -> Path:
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache") / "peopleflow"


def _numba_cache_dir() -> str:
    """numba caches a compiled kernel beside its source and recompiles it when that file
    changes, but not when a kernel it calls, in another file, changes (the tracker's calls
    the clustering's). A cache folder named after the sources of all our kernels can
    only ever serve kernels compiled from exactly those sources. It is the package's
    __pycache__ where that can be written (a checkout, a venv of one's own), else the
    user's cache folder (a site-packages owned by root); numba names the subfolders
    after the sources' paths, so several installs can share that one."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for path in sorted(here.glob("*.py")):
        text = path.read_bytes()
        if b"numba.njit" in text:
            h.update(path.name.encode() + b"\0" + text)
    name = f"numba-{h.hexdigest()[:12]}"
    local = here / "__pycache__" / name
    if _writable(local):
        return str(local)
    try:
        return str(_user_cache() / name)
    except RuntimeError:  # no home folder to find: numba warns that it cannot cache, and compiles
        return str(local)


os.environ.setdefault("NUMBA_CACHE_DIR", _numba_cache_dir())
