"""A day unattended in two minutes: tools/soak.py runs a live site of fake sensors in compressed
time (clock.py, 720x) and checks memory, sequences, rotation, retention and clock drift."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from busutil import REPO


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_day_in_compressed_time_keeps_memory_flat_sequences_whole_and_follows_drift(tmp_path):
    report_path = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(REPO / "tools" / "soak.py"), "--hours", "24", "--scale", "720",
                        "--out", str(tmp_path / "soak"), "--json", str(report_path)],
                       capture_output=True, text=True, timeout=540)
    print(r.stdout)
    assert report_path.is_file(), r.stdout + r.stderr[-3000:]
    report = json.loads(report_path.read_text())
    log = (tmp_path / "soak" / "run.log").read_text()
    assert report["data_hours"] == 24 and report["scale"] == 720
    failed = [name for name, ok in report["checks"].items() if not ok]
    assert not failed, f"{failed}\n{r.stdout}\n{log[-3000:]}"
    assert r.returncode == 0
    # what the checks stand on, so a check that passes vacuously fails here
    assert set(report["memory"]) >= {"sick", "hokuyo", "fusion", "tracking", "events", "recorder"}
    assert len(report["files"]) >= 12, "a file per data hour, half a day of them kept"
    for sid, d in report["drift"].items():
        assert d["scans"] > 1000, sid
        # not following the drift would leave the stamps seconds off by the end of the day
        assert d["unfollowed_error_s"] > 1.0
    scans = [t for t in report["sequences"] if t.endswith("/scan")]
    assert len(scans) == 2 and all(report["sequences"][t]["messages"] > 1000 for t in scans)
