"""Helpers for recorder tests: a site file on disk, the recorder as a real process, scan messages."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from peopleflow import messages

RUNNER = (
    "import sys; from pathlib import Path\n"
    "from peopleflow.config import load_site\n"
    "from peopleflow.services.base import run_service, ServiceOptions\n"
    "from peopleflow.services import recorder\n"
    "fast = sys.argv[3] == 'fast'\n"
    "sys.exit(run_service(load_site(sys.argv[1]), 'recorder', recorder.main,"
    " ServiceOptions(out_dir=Path(sys.argv[2]), fast=fast)))\n"
)


def write_site(folder: Path, name: str, sensors: tuple[str, ...] = ("sick",), recorder: str = "") -> Path:
    text = f'[site]\nname = "{name}"\n'
    for i, sid in enumerate(sensors):
        pose = f"pose = {{ x = {float(i)}, y = 0.5, yaw = 0.25 }}\n"
        text += f'[[sensor]]\nid = "{sid}"\nmodel = "sick_lms1xx"\nsource = "sim"\n{pose}'
    if recorder:
        text += f"[recorder]\n{recorder}\n"
    path = folder / "site.toml"
    path.write_text(text)
    return path


def start_recorder(site_path: Path, out: Path, env: dict[str, str], fast: bool = True) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", RUNNER, str(site_path), str(out), "fast" if fast else "live"],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def scan_payloads(sensor: str, n: int, t0_ns: int = 1_375_192_800_000_000_000, period_ns: int = 20_000_000,
                  beams: int = 1081, variants: int = 16) -> list[bytes]:
    """n encoded scan messages (seq 0..n-1); the ranges cycle through a few random profiles."""
    rng = np.random.default_rng(7)
    profiles = []
    for _ in range(variants):
        r = rng.uniform(0.5, 20.0, beams).astype(np.float32)
        r[rng.random(beams) < 0.05] = np.nan
        profiles.append(messages.f32_bytes(r))
    out = []
    for i in range(n):
        msg = messages.make("scan", sensor, i, t0_ns + i * period_ns, sensor=sensor, angle_min=-2.356194490192345,
                            angle_increment=0.004363323129985824, range_min=0.05, range_max=20.0,
                            ranges=profiles[i % variants])
        out.append(messages.encode(msg, check=False))
    return out
