"""Live against offline: the same simulated site through `run --fast` and `run` at recorded
speed, both scored against the simulator's truth; prints MOTA and id switches of each, and
the live CPU of each service (per sensor, and how many lasers one 2-core machine takes).

    .venv/bin/python tools/bench_live.py                                  # the hall, 2 lasers, 180 s
    .venv/bin/python tools/bench_live.py --site tools/sites/hall8.toml --duration 120 --seed 3

Each run has its own loopback endpoint; the true calibration is used (calibration is not
what is measured). The host's load moves live figures: it is printed with each run.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

from peopleflow import evaluation as ev

PEOPLEFLOW = [sys.executable, "-m", "peopleflow.cli"]


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def simulate(site_or_preset: str, duration: float, seed: int, folder: Path) -> Path:
    subprocess.run([*PEOPLEFLOW, "simulate", site_or_preset, "--duration", str(duration), "--seed", str(seed),
                    "--include-poses", "--quiet", "--out", str(folder)], check=True)
    shutil.copy(folder / "truth" / "calibration.json", folder / "calibration.json")
    site = folder / "site.toml"
    text = site.read_text()
    if "[calibration]" not in text:
        site.write_text(text + '\n[calibration]\nfile = "calibration.json"\n')
    return site


def run(site: Path, out: Path, fast: bool) -> dict:
    """One run; its score, CPU per service (seconds) and wall time."""
    env = dict(os.environ, PEOPLEFLOW_BUS=_endpoint())
    load = os.getloadavg()[0]
    t = time.monotonic()
    r = subprocess.run([*PEOPLEFLOW, "run", str(site), "--out", str(out), *(["--fast"] if fast else [])],
                       env=env, capture_output=True, text=True)
    wall = time.monotonic() - t
    if r.returncode != 0:
        raise SystemExit(f"run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    cpu = {m.group(1): float(m.group(2)) for m in re.finditer(r"^  (\S+)\s+\S+.*?cpu_s=([0-9.]+)", r.stderr, re.M)}
    return dict(score=score(site.parent, out), cpu=cpu, wall=wall, load=(load, os.getloadavg()[0]))


def score(sim: Path, out: Path) -> ev.MotResult:
    truth = ev.read_tracks(sim / "truth" / "tracks.csv")
    ev.mark_visible(truth)
    return ev.clear_mot(truth, ev.read_tracks(out / "tracks.csv"), 0.5)


def compare(site_or_preset: str, duration: float, seed: int, folder: Path) -> tuple[dict, dict]:
    site = simulate(site_or_preset, duration, seed, folder / "sim")
    return run(site, folder / "fast", fast=True), run(site, folder / "live", fast=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--site", default="hall", help="a preset or a site file with sim sensors (default: hall)")
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--folder", type=Path, default=Path("/tmp/bench_live"))
    args = ap.parse_args(argv)
    shutil.rmtree(args.folder, ignore_errors=True)
    fast, live = compare(args.site, args.duration, args.seed, args.folder)
    print(f"{'':6} {'MOTA':>6} {'IDsw':>5} {'FP':>6} {'miss':>6} {'wall s':>7} {'load':>10}")
    for name, r in (("fast", fast), ("live", live)):
        m = r["score"]
        print(f"{name:6} {m.mota:6.3f} {m.id_switches:5d} {m.false_positives:6d} {m.misses:6d} {r['wall']:7.1f} "
              f"{r['load'][0]:4.1f}->{r['load'][1]:<4.1f}")
    d = live["score"].mota - fast["score"].mota
    print(f"live - fast: MOTA {d:+.3f}, id switches {live['score'].id_switches - fast['score'].id_switches:+d}")
    sensors = [n for n in live["cpu"] if n not in ("recorder", "timesync", "fusion", "tracking", "events")]
    total = sum(live["cpu"].values()) / args.duration
    print("live CPU, % of one core: " + ", ".join(f"{n} {100 * c / args.duration:.1f}" for n, c in live["cpu"].items()))
    print(f"whole graph {100 * total:.1f} % of a core for {len(sensors)} lasers "
          f"({100 * total / max(len(sensors), 1):.1f} % per laser, stages included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
