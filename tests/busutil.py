"""Helpers for tests on the real bus: every test gets its own site name and loopback endpoint."""

from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Literal

from peopleflow.config import Site, parse_site

try:
    import fcntl
except ImportError:  # not on Windows: the bind test alone decides there
    fcntl = None

REPO = Path(__file__).resolve().parents[1]
PEOPLEFLOW = str(REPO / ".venv" / "bin" / "peopleflow")


# --- free_port: a loopback port no one else takes before the test binds it -------------
#
# A port the kernel hands out for bind(0) comes from the ephemeral range, which every
# outgoing connection also draws from (zenoh's links, the drivers' sockets, other test runs
# on the host): closed again to be handed over, it can be taken before the test binds it.
# So the ports come from below that range, which the kernel never gives away on its own,
# and are claimed: by a lock file held for the life of the process (against the other
# processes running tests on the host) and by a set (never twice in one session: a port an
# earlier test used may still hold connections in TIME_WAIT, and the supervisor's
# check_endpoint_free binds without SO_REUSEADDR). A port that cannot be bound now is skipped.
# zenoh itself cannot listen on port 0 here: every service is told the endpoint to connect to
# before the listener exists (and each service's own listener already uses port 0).

PORT_LOCKS = Path(tempfile.gettempdir()) / "peopleflow-test-ports"
_claimed: dict[int, int | None] = {}  # port -> fd of its lock file (None: no locking here)
_claim_lock = threading.Lock()
_next: list[int] = []  # where this process goes on looking, in _port_range()


def _port_range() -> range:
    """The 12,000 ports below the kernel's ephemeral range (or above it, if that is low)."""
    try:
        lo, hi = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        lo, hi = 32768, 60999  # Linux's default (macOS's, 49152-65535, is above it too)
    below, above = range(max(1024, lo - 12000), lo), range(hi + 1, min(65536, hi + 1 + 12000))
    return below if len(below) >= len(above) else above


def _lock_port(port: int) -> int | None | Literal[False]:
    """The fd of the port's lock file, now ours; False if another process holds it; None if
    lock files cannot be used here (then the bind test alone decides)."""
    if fcntl is None:
        return None
    try:
        PORT_LOCKS.mkdir(exist_ok=True)
        fd = os.open(PORT_LOCKS / f"{port}.lock", os.O_CREAT | os.O_RDWR, 0o666)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    return fd


def _bindable(port: int) -> bool:
    with socket.socket() as s:  # as the supervisor checks it: no SO_REUSEADDR
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A loopback TCP port for a test's listener, unique on the host while this process runs."""
    ports = _port_range()
    with _claim_lock:
        if not _next:  # processes start at different places: fewer lock files to skip
            _next.append(random.Random(os.getpid() ^ time.time_ns()).randrange(len(ports)))
        for _ in range(len(ports)):
            port = ports[_next[0] % len(ports)]
            _next[0] += 1
            if port in _claimed:
                continue
            fd = _lock_port(port)
            if fd is False:
                continue
            if not _bindable(port):
                if fd is not None:
                    os.close(fd)
                continue
            _claimed[port] = fd
            return port
    raise RuntimeError(f"no free port in {ports}")


def unique_site_name(prefix: str = "t") -> str:
    return f"{prefix}{uuid.uuid4().hex[:10]}"


def isolated_env(endpoint: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PEOPLEFLOW_BUS"] = endpoint
    env["PYTHONUNBUFFERED"] = "1"
    return env


def memory_site(name: str | None = None, sensors: int = 1) -> Site:
    raw = {
        "site": {"name": name or unique_site_name()},
        "sensor": [{"id": f"s{i}", "model": "sick_lms1xx", "source": "sim"} for i in range(sensors)],
    }
    return parse_site(raw, None)


def python(*args: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], env=env, stdin=subprocess.DEVNULL)


def simulated_hall(folder: Path, seconds: float, prefix: str = "t", extra: str = "") -> Path:
    """`peopleflow simulate hall` (poses included) under a site name of its own, so its bus
    keys never mix with another run's; `extra` is appended to the site file."""
    import re

    r = subprocess.run([PEOPLEFLOW, "simulate", "hall", "--duration", str(seconds), "--include-poses",
                        "--out", str(folder)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    site = folder / "site.toml"
    site.write_text(re.sub(r'(?m)^name = "hall"$', f'name = "{unique_site_name(prefix)}"', site.read_text(), count=1)
                    + extra)
    return site


def run_live_driven(site_path: Path, out: Path, err_path: Path, drive, wait_s: float):
    """`peopleflow run SITE --out OUT` live on a bus of its own, stderr into err_path, while
    `drive(endpoint, proc)` (a coroutine function: kill a service, fill a disk, ...) runs;
    then the run may take wait_s to end by itself, else SIGTERM, then SIGKILL.
    Returns (what drive returned, the run's exit status, its stderr)."""
    import asyncio
    import signal

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with err_path.open("w") as err_file:
        proc = subprocess.Popen([PEOPLEFLOW, "run", str(site_path), "--out", str(out)], env=isolated_env(endpoint),
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_file)
        try:
            result = asyncio.run(drive(endpoint, proc))
            proc.wait(timeout=wait_s)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    return result, proc.returncode, err_path.read_text()
