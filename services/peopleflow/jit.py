"""numba's set-up for a process: where compiled kernels are cached, and their warm-up.

Call `configure_cache()` before anything imports numba (numba reads NUMBA_CACHE_DIR when it
is first imported, and a kernel module picks its cache when it is imported): the CLI
does it first thing, the test suite in conftest.py, the tools before their imports. The
algorithms stay pure; nothing here runs at their import.

Why a folder of our own: numba caches a compiled kernel beside its source and recompiles
it when that file changes, but not when a kernel it calls, in another file, changes (the
tracker's calls the clustering's). A cache folder named after the sources of all our
kernels (`numba-<hash>`) can only ever serve kernels compiled from exactly those sources.
It goes under the user's NUMBA_CACHE_DIR when set, else in the package's __pycache__
where that can be written (a checkout, a venv of one's own), else in the user's cache
folder (a site-packages owned by root); numba names the subfolders after the sources'
paths, so several installs can share one.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path

ALGORITHMS = Path(__file__).resolve().parent / "algorithms"
_OURS = re.compile(r"numba-[0-9a-f]{12}")  # a folder this module named (a parent process set it)


def kernels_hash(folder: Path = ALGORITHMS) -> str:
    """Of the sources of every module in `folder` that compiles kernels."""
    h = hashlib.sha1()
    for path in sorted(folder.glob("*.py")):
        text = path.read_bytes()
        if b"numba.njit" in text:
            h.update(path.name.encode() + b"\0" + text)
    return h.hexdigest()[:12]


def cache_dir(environ: Mapping[str, str] = os.environ, package: Path = ALGORITHMS) -> str:
    """The cache folder for the kernels of `package`'s sources (see the module docstring)."""
    name = f"numba-{kernels_hash(package)}"
    user = environ.get("NUMBA_CACHE_DIR", "")
    if user:
        base = Path(user)
        if _OURS.fullmatch(base.name):  # inherited from our parent: its base, our sources
            base = base.parent
        return str(base / name)
    local = package / "__pycache__" / name
    if _writable(local):
        return str(local)
    try:
        return str(_user_cache(environ) / name)
    except RuntimeError:  # no home folder to find: numba warns that it cannot cache, and compiles
        return str(local)


def configure_cache() -> str:
    """Point numba at cache_dir() for this process and its children; returns the folder."""
    folder = cache_dir()
    os.environ["NUMBA_CACHE_DIR"] = folder
    if "numba" in sys.modules:  # imported already, no kernel yet: make it read the setting again
        from numba.core import config

        config.reload_config()
    return folder


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) every kernel a live frame calls."""
    configure_cache()
    from .algorithms import fusion, leg_features, people, tracker

    tracker.warm_up()
    fusion.warm_up()
    people.warm_up()
    leg_features.warm_up()  # the boosted detector's


def _writable(folder: Path) -> bool:
    """Whether `folder` can be made and written: its nearest existing ancestor decides."""
    for p in (folder, *folder.parents):
        if p.exists():
            return p.is_dir() and os.access(p, os.W_OK | os.X_OK)
    return False


def _user_cache(environ: Mapping[str, str]) -> Path:
    xdg = environ.get("XDG_CACHE_HOME", "")
    return (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache") / "peopleflow"
