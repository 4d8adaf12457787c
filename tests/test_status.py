"""`peopleflow status`: a live run seen from its bus (real processes on a real, isolated bus), what
it says with nothing on the bus or a bad site file, and how it judges what it heard."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from collections import deque
from pathlib import Path
from typing import Any

import pytest

from busutil import PEOPLEFLOW, free_port, isolated_env, memory_site, unique_site_name
from peopleflow import graph
from peopleflow.commands import status
from peopleflow.config import load_site
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario


def live_site(folder: Path) -> Path:
    """A simulated hall of 60 s under a site name of its own, its sensors' clocks aligned by the
    true calibration (else the reference's log starts 25 s after the other's, and so would fusion)."""
    site = write_scenario(presets.get("hall"), 60.0, folder, seed=5, include_poses=True)
    shutil.copy(folder / "truth" / "calibration.json", folder / "calibration.json")
    text = site.read_text()
    assert '\nname = "hall"\n' in text
    site.write_text(text.replace('\nname = "hall"\n', f'\nname = "{unique_site_name("st")}"\n', 1))
    return site


def status_cmd(site: Path, env: dict[str, str], *extra: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([PEOPLEFLOW, "status", "--site", str(site), *extra], env=env, capture_output=True,
                          text=True, timeout=timeout)


def status_json(site: Path, env: dict[str, str]) -> tuple[int, dict[str, Any]]:
    r = status_cmd(site, env, "--json")
    return r.returncode, json.loads(r.stdout)


def wait_status(site: Path, env: dict[str, str], until, deadline: float) -> tuple[int, dict[str, Any]]:
    """Ask `status --json` until `until(rc, doc)` holds or the deadline passes; the last answer."""
    while True:
        rc, doc = status_json(site, env)
        if until(rc, doc) or time.monotonic() > deadline:
            return rc, doc


def test_status_of_a_live_run_and_of_a_restart(tmp_path):
    site_path = live_site(tmp_path / "sim")
    site = load_site(site_path)
    names = [s.name for s in graph.services(site)]
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    run = subprocess.Popen([PEOPLEFLOW, "run", str(site_path), "--out", str(tmp_path / "out")], env=env,
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # every service running, and the reference sensor's scans flowing (fusion makes frames of them)
        rc, doc = wait_status(site_path, env, lambda rc, d: rc == 0 and all(
            (d["services"][s.id]["rate_hz"] or 0) > 0 for s in site.sensors), time.monotonic() + 40)
        assert rc == 0, doc["problems"]
        assert doc["health"] == "running" and doc["site"] == site.name
        assert list(doc["services"])[:len(names)] == names
        for name in names:
            entry = doc["services"][name]
            assert entry["alive"] and entry["state"] == "running", (name, entry)
            assert isinstance(entry["pid"], int)
        for s in site.sensors:
            assert doc["services"][s.id]["rate_hz"] > 0, doc["services"][s.id]
        restarts_before = doc["supervisor"]["restarts"] or 0  # no status before a first failure
        victim = "events"
        old_pid = doc["services"][victim]["pid"]

        os.kill(old_pid, signal.SIGKILL)
        rc, doc = wait_status(site_path, env, lambda rc, d: rc == 0 and (d["supervisor"]["restarts"] or 0) > restarts_before
                              and d["services"][victim]["pid"] != old_pid, time.monotonic() + 25)
        assert (doc["supervisor"]["restarts"] or 0) > restarts_before, doc["supervisor"]
        assert doc["supervisor"]["state"] == "running" and not doc["supervisor"]["given_up"]
        entry = doc["services"][victim]
        assert entry["pid"] != old_pid and entry["state"] == "running", entry
        assert rc == 0, doc["problems"]

        # the table for a person: every service, and the same health
        r = status_cmd(site_path, env)
        assert r.returncode == 0, r.stdout + r.stderr
        rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.split()}
        for name in names:
            assert "running" in rows[name], r.stdout
        assert "health: running (exit 0)" in r.stdout
    finally:
        run.send_signal(signal.SIGTERM)
        try:
            _, err = run.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            run.kill()
            _, err = run.communicate()
    assert run.returncode in (0, 130), err[-3000:]


def test_nothing_on_the_bus_is_exit_2_and_one_line(tmp_path):
    site_path = tmp_path / "site.toml"
    site_path.write_text(f'[site]\nname = "{unique_site_name("st")}"\n\n'
                         '[[sensor]]\nid = "s0"\nmodel = "sick_lms1xx"\nsource = "tcp://127.0.0.1:1"\n')
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")  # no one listens there
    t0 = time.monotonic()
    r = status_cmd(site_path, env, "--json", timeout=20)
    assert time.monotonic() - t0 < 10
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothing on the bus" in lines[0], r.stderr
    doc = json.loads(r.stdout)
    assert doc["health"] == "unreachable" and doc["exit"] == 2


def test_a_bad_site_file_is_exit_2_and_one_line(tmp_path):
    bad = tmp_path / "site.toml"
    bad.write_text('[site]\nname = "x"\n[recorder]\nflush = 1\n')
    r = status_cmd(bad, isolated_env(f"tcp/127.0.0.1:{free_port()}"), "--json", timeout=20)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "flush" in lines[0], r.stderr


# --- how what was heard is judged (no processes) ---------------------------------------------

def _status(service: str, seq: int, stamp_s: float, state: str = "running", message: str = "",
            **counters: Any) -> dict[str, Any]:
    return {"kind": "status", "v": 1, "source": service, "seq": seq, "stamp_ns": int(stamp_s * 1e9),
            "service": service, "state": state, "message": message, "counters": counters}


def _heard(now: float, site, skip: tuple[str, ...] = (), stale: tuple[str, ...] = ()) -> status.Heard:
    """Two heartbeats a second apart of every service of the site's graph."""
    heard = status.Heard()
    for i, spec in enumerate(graph.services(site)):
        if spec.name in skip:
            continue
        last = now - (10.0 if spec.name in stale else 0.2)
        q = heard.status.setdefault(spec.name, deque())
        for k, t in enumerate((last - 1.0, last)):
            q.append((int(t * 1e9), _status(spec.name, k, t, pid=100 + i, cpu_s=0.5 * k, scans=25 * k, frames=25 * k)))
    return heard


def test_report_running_degraded_and_hung():
    site = memory_site(sensors=2)
    expected = graph.services(site)
    alive = {s.name for s in expected}
    now = time.time()

    report = status.build_report(site, _heard(now, site), alive, expected, 2.5, "tcp/x")
    assert report["exit"] == 0 and report["health"] == "running", report["problems"]
    assert report["services"]["fusion"]["rate_hz"] == pytest.approx(25.0)
    assert report["services"]["s0"]["rate_from"] == "counters"  # no scans heard on the bus here
    assert report["services"]["fusion"]["cpu_pct"] == pytest.approx(50.0)

    report = status.build_report(site, _heard(now, site, skip=("tracking",)), alive - {"tracking"}, expected, 2.5, "x")
    assert report["exit"] == 1 and report["problems"] == ["tracking: not alive"]

    report = status.build_report(site, _heard(now, site, stale=("fusion",)), alive, expected, 2.5, "x")
    assert report["exit"] == 1 and report["problems"][0].startswith("fusion: no status for")

    heard = _heard(now, site, skip=("tracking",))
    heard.status["supervisor"] = deque([(int(now * 1e9), _status(
        "supervisor", 9, now - 50, state="degraded", message="tracking given up: failed 9 times within an hour; last: exit status 1",
        restarts=8, given_up=1))])
    report = status.build_report(site, heard, alive - {"tracking"}, expected, 2.5, "x")
    assert report["exit"] == 1 and report["health"] == "degraded"
    assert report["supervisor"]["given_up"] == ["tracking"] and report["supervisor"]["restarts"] == 8
    assert report["services"]["tracking"]["given_up"].startswith("failed 9 times")
    assert report["problems"] == ["tracking: given up: failed 9 times within an hour; last: exit status 1"]
    assert "given up" in status.render_table(report)

    report = status.build_report(site, status.Heard(), set(), expected, 2.5, "x")
    assert report["exit"] == 2 and report["health"] == "unreachable"


def test_given_up_reasons_keep_their_own_semicolons():
    got = status.given_up_of("a given up: x; y; b given up: z", ["a", "b"])
    assert got == {"a": "x; y", "b": "z"}
    assert status.given_up_of("", ["a"]) == {}
