"""`peopleflow inspect` as users run it: a subprocess of the installed command."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

COLUMNS = ["log", "topic", "span_ms", "scans", "interval_ms", "beams", "from_deg", "to_deg",
           "bad", "empty", "duplicates", "backwards"]


def peopleflow() -> list[str]:
    exe = REPO / ".venv" / "bin" / "peopleflow"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("peopleflow")
    return [found] if found else [sys.executable, "-m", "peopleflow.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*peopleflow(), "inspect", *args], capture_output=True, text=True, timeout=120)


def table(stdout: str) -> list[dict[str, str]]:
    lines = stdout.strip().splitlines()
    assert lines[0].split() == COLUMNS
    return [dict(zip(COLUMNS, line.split(), strict=True)) for line in lines[1:]]


def sick_line(stamp: int, value: int) -> str:
    return ";".join([str(stamp)] + ["3"] * 21 + [str(value)] * 1081)


def test_inspect_text_logs_figures_and_reports(tmp_path: Path) -> None:
    sick = tmp_path / "SICK.csv"
    lines = [sick_line(1375192800041 + 20 * i, 1000 + i) for i in range(5)]
    lines.insert(2, sick_line(1375192800081, 1007)[:3000])  # a truncated line 3
    sick.write_text("\n".join(lines) + "\n\n")
    hok = tmp_path / "HOK.txt"
    hok.write_text("".join(f"time 2013-07-30T14:00:0{i}.000 " + " ".join(["1.5"] * 721) + "\n" for i in range(4)))
    res = run(str(sick), str(hok))
    assert res.returncode == 0, res.stderr
    rows = table(res.stdout)
    assert [r["log"] for r in rows] == [str(sick), str(hok)]
    s, h = rows
    assert (s["span_ms"], s["scans"], s["interval_ms"], s["beams"], s["bad"], s["empty"]) == (
        "80.000", "5", "20.000", "1081", "1", "1")
    assert (s["from_deg"], s["to_deg"], s["topic"]) == ("-135.00", "135.00", "-")
    assert (h["span_ms"], h["scans"], h["interval_ms"], h["beams"], h["bad"]) == ("3000.000", "4", "1000.000", "721", "0")
    assert (h["from_deg"], h["to_deg"]) == ("-90.00", "90.00")
    got = lines[2].count(";") + 1
    assert res.stderr.splitlines() == [f"{sick}:3: expected 1103 fields, got {got}"]


def test_inspect_csv_output(tmp_path: Path) -> None:
    p = tmp_path / "pre.csv"
    p.write_text("".join(";".join([str(1000 + 100 * i)] + ["500"] * 1081) + "\n" for i in range(3)))
    res = run("--csv", str(p))
    assert res.returncode == 0, res.stderr
    head, row = res.stdout.strip().splitlines()
    assert head.split(",") == COLUMNS
    assert row.split(",")[2:6] == ["200.000", "3", "100.000", "1081"]


def test_inspect_missing_file_exits_2_with_one_line(tmp_path: Path) -> None:
    good = tmp_path / "ok.csv"
    good.write_text(sick_line(1, 1) + "\n")
    missing = tmp_path / "nope.csv"
    res = run(str(good), str(missing))
    assert res.returncode == 2
    assert res.stdout == ""
    assert res.stderr.splitlines() == [f"peopleflow inspect: {missing}: file not found"]


def test_inspect_unknown_model_exits_2(tmp_path: Path) -> None:
    good = tmp_path / "ok.csv"
    good.write_text(sick_line(1, 1) + "\n")
    res = run("--model", "lms9000", str(good))
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1 and "lms9000" in res.stderr


@pytest.mark.realdata
def test_inspect_real_logs(shared_data: Path) -> None:
    demo = shared_data / "leg_tracker" / "demo_stationary_simple_environment.bag"
    neg = shared_data / "leg_tracker" / "negative_2.bag"
    intel = shared_data / "carmen" / "intel-corrected.log.gz"
    killian = shared_data / "carmen" / "killian.g2o.zip"
    sick = shared_data / "sick" / "rms_1xxx_lms_1xx_movement_off.bag"
    res = run(str(demo), str(neg), str(intel), str(killian), str(sick))
    assert res.returncode == 0, res.stderr
    rows = {(Path(r["log"]).name, r["topic"]): r for r in table(res.stdout)}
    assert set(rows) == {
        (demo.name, "/scan"), (neg.name, "/left_scan"), (neg.name, "/right_scan"), (neg.name, "/rear_scan"),
        (intel.name, "-"), (killian.name, "-"), (sick.name, "/sick_lms_1xx/scan"),
    }
    figures = {k: (r["scans"], r["beams"]) for k, r in rows.items()}
    assert figures[(demo.name, "/scan")] == ("1265", "512")
    assert figures[(neg.name, "/left_scan")] == ("435", "768")
    assert figures[(neg.name, "/rear_scan")] == ("435", "768")
    assert figures[(neg.name, "/right_scan")] == ("434", "768")
    assert figures[(intel.name, "-")] == ("910", "180")
    assert figures[(killian.name, "-")] == ("3873", "180")
    assert figures[(sick.name, "/sick_lms_1xx/scan")] == ("89", "541")
    for r in rows.values():  # mean interval = span / (scans - 1)
        assert float(r["interval_ms"]) == pytest.approx(float(r["span_ms"]) / (int(r["scans"]) - 1), abs=1e-3)
    d = rows[(demo.name, "/scan")]
    assert 95.0 < float(d["interval_ms"]) < 105.0 and 120_000 < float(d["span_ms"]) < 130_000
    assert (d["from_deg"], rows[(neg.name, "/left_scan")]["from_deg"]) == ("-90.00", "-135.00")
    # intel's jittered CARMEN stamps are reported (stderr) and counted
    assert rows[(intel.name, "-")]["backwards"] == str(len(res.stderr.splitlines()))

    only = run("--topic", "rear_scan", str(neg))
    assert only.returncode == 0
    assert [(r["topic"], r["scans"]) for r in table(only.stdout)] == [("/rear_scan", "435")]


def test_inspect_ros2_bag_folder(tmp_path: Path) -> None:
    from test_readers import BASE, MS, write_bag

    bag = tmp_path / "ros2_mcap"
    write_bag(bag, "mcap", [(BASE + i * 100 * MS + 7, BASE + i * 100 * MS, [1.0] * 5) for i in range(4)])
    res = run(str(bag))
    assert res.returncode == 0, res.stderr
    (row,) = table(res.stdout)
    assert (row["topic"], row["span_ms"], row["scans"], row["interval_ms"], row["beams"]) == (
        "/scan", "300.000", "4", "100.000", "5")
    assert (row["from_deg"], row["to_deg"]) == (f"{math.degrees(-1.0):.2f}", f"{math.degrees(1.0):.2f}")
