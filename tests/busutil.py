"""Helpers for tests on the real bus: every test gets its own site name and loopback endpoint."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

from peopleflow.config import Site, parse_site

REPO = Path(__file__).resolve().parents[1]
PEOPLEFLOW = str(REPO / ".venv" / "bin" / "peopleflow")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
