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


# --- captures, files that are not logs, empty files --------------------------------------

NOT_A_LOG = "not a recognised log (expected SICK CSV, Hokuyo text, CARMEN, ROS 1/2 bag or peopleflow capture .mcap)"
CHANNEL_COLUMNS = ["log", "topic", "kind", "messages"]
T0 = 1_800_000_000_000_000_000  # log times: the recorder's receive clock
MS = 1_000_000


def tables(stdout: str) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    """The scan table and the channel table (after a blank line) of a capture's output."""
    scan_part, _, chan_part = stdout.strip().partition("\n\n")
    lines = chan_part.splitlines()
    assert lines[0].split() == CHANNEL_COLUMNS
    return table(scan_part), [dict(zip(CHANNEL_COLUMNS, line.split(), strict=True)) for line in lines[1:]]


def write_capture(folder: Path, rotate_s: float | None = None) -> tuple[dict[str, list[int]], set[int]]:
    """A capture as the recorder writes it: 50 sick scans (20 ms, 1081 beams) with one message
    that does not decode and one scan without beams among them, 20 hokuyo scans (100 ms, 721
    beams), detections, tracks, events, status and a schemaless channel. Returns topic -> log
    times of its messages, and the log times of the two scan-channel messages that are not scans."""
    from message_examples import examples
    from peopleflow import messages
    from peopleflow.bus import Keys
    from peopleflow.io.mcap_writer import CaptureWriter, bus_channel
    from recorder_util import scan_payloads

    keys = Keys("hall")
    ex = {kind: messages.encode(m) for kind, m in examples().items()}
    sick = scan_payloads("sick", 50)
    hok = scan_payloads("hokuyo", 20, period_ns=100_000_000, beams=721, variants=4)
    empty = messages.encode(messages.make("scan", "sick", 99, 1_375_192_800_000_000_000, sensor="sick",
                                          angle_min=-2.35, angle_increment=0.0043, ranges=b""), check=False)
    plan: list[tuple[str, str | None, bytes]] = []
    for i, p in enumerate(sick):
        plan.append((keys.scan("sick"), "scan", p))
        if i == 10:
            plan.append((keys.scan("sick"), "scan", b"\xc1 not msgpack"))  # the 12th message of the channel
        if i == 30:
            plan.append((keys.scan("sick"), "scan", empty))
        if i % 5 == 0:
            plan.append((keys.detections, "detections", ex["detections"]))
        if i % 7 == 0:
            plan.append((keys.tracks, "tracks", ex["tracks"]))
        if i < 20:
            plan.append((keys.scan("hokuyo"), "scan", hok[i]))
        if i in (3, 40):
            plan.append((keys.events("enter"), "event", ex["event"]))
        if i % 25 == 0:
            plan.append((keys.status("fusion"), "status", ex["status"]))
            plan.append(("foxglove/scan/sick", None, b"{}"))
    written: dict[str, list[int]] = {}
    odd: set[int] = set()
    kw = {"rotate_s": rotate_s} if rotate_s else {}
    with CaptureWriter(folder, **kw) as w:
        for k, (topic, kind, payload) in enumerate(plan):
            log_time = T0 + k * 10 * MS
            w.write(topic, payload, log_time, 0, bus_channel(topic, kind) if kind else None)
            written.setdefault(topic, []).append(log_time)
            if payload in (empty, b"\xc1 not msgpack"):
                odd.add(log_time)
    return written, odd


def test_inspect_capture_scan_figures_and_channel_counts(tmp_path: Path) -> None:
    from peopleflow.io.mcap_writer import capture_set

    folder = tmp_path / "out"
    written, odd = write_capture(folder, rotate_s=0.3)
    files = capture_set(folder)
    assert len(files) > 2  # a rotated capture: the folder is read as one
    res = run(str(folder))
    assert res.returncode == 0, res.stderr
    rows, chans = tables(res.stdout)
    by_topic = {r["topic"]: r for r in rows}
    assert set(by_topic) == {"pf/hall/sensor/sick/scan", "pf/hall/sensor/hokuyo/scan"}
    assert all(r["log"] == str(folder) for r in rows + chans)
    s, h = by_topic["pf/hall/sensor/sick/scan"], by_topic["pf/hall/sensor/hokuyo/scan"]
    assert [s[c] for c in COLUMNS[2:]] == ["980.000", "50", "20.000", "1081", "-135.00", "135.00", "1", "1", "0", "0"]
    assert [h[c] for c in COLUMNS[2:]] == ["1900.000", "20", "100.000", "721", "-135.00", "45.00", "0", "0", "0", "0"]
    assert {c["topic"]: (c["kind"], int(c["messages"])) for c in chans} == {
        "pf/hall/detections": ("detections", 10), "pf/hall/tracks": ("tracks", 8),
        "pf/hall/events/enter": ("event", 2), "pf/hall/status/fusion": ("status", 2),
        "foxglove/scan/sick": ("-", 2),
    }
    assert {c["topic"]: int(c["messages"]) for c in chans} == {
        t: len(v) for t, v in written.items() if not t.endswith("/scan")}
    # the one message that does not decode is reported as <capture>:<topic>:<n>, the empty scan only counted
    (line,) = res.stderr.splitlines()
    assert line.startswith(f"{folder}:pf/hall/sensor/sick/scan:12: not msgpack")

    # the first file of the set alone: what was logged before the first rotation
    first = files[0]
    res = run("--csv", str(first))
    assert res.returncode == 0, res.stderr
    scan_csv, _, chan_csv = res.stdout.strip().partition("\n\n")
    head, *lines = scan_csv.splitlines()
    assert head.split(",") == COLUMNS and chan_csv.splitlines()[0].split(",") == CHANNEL_COLUMNS
    got = {line.split(",")[1]: int(line.split(",")[3]) for line in lines}
    in_first = {t: sum(1 for lt in v if lt < T0 + 300 * MS and lt not in odd) for t, v in written.items()}
    assert got == {"pf/hall/sensor/hokuyo/scan": in_first["pf/hall/sensor/hokuyo/scan"],
                   "pf/hall/sensor/sick/scan": in_first["pf/hall/sensor/sick/scan"]}
    assert 0 < got["pf/hall/sensor/sick/scan"] < 50

    only = run("--topic", "hokuyo", str(folder))
    assert only.returncode == 0, only.stderr
    assert [(r["topic"], r["scans"]) for r in table(only.stdout)] == [("pf/hall/sensor/hokuyo/scan", "20")]


def test_inspect_truncated_capture_is_one_line_pointing_to_recover(tmp_path: Path) -> None:
    from peopleflow.bus import Keys
    from peopleflow.io.capture import iter_raw
    from peopleflow.io.mcap_writer import CaptureWriter, bus_channel
    from recorder_util import scan_payloads

    key = Keys("hall").scan("sick")
    with CaptureWriter(tmp_path, chunk_size=20_000) as w:
        for i, p in enumerate(scan_payloads("sick", 200)):
            w.write(key, p, T0 + i * MS, 0, bus_channel(key, "scan"))
    cut = tmp_path / "cut.mcap"
    data = (tmp_path / "capture.mcap").read_bytes()
    cut.write_bytes(data[: len(data) * 6 // 10])
    kept = sum(1 for m in iter_raw(cut, report=None) if m.topic == key)
    assert 0 < kept < 200
    res = run(str(cut))
    assert res.returncode == 2
    (line,) = res.stderr.splitlines()
    assert line.startswith(f"peopleflow inspect: {cut}: truncated at byte ")
    assert f"`peopleflow recover {cut}`" in line
    (row,) = table(res.stdout)  # the figures up to the damage
    assert (row["topic"], row["scans"], row["span_ms"]) == (key, str(kept), f"{(kept - 1) * 20:.3f}")


def test_inspect_mcap_that_is_not_a_peopleflow_capture(tmp_path: Path) -> None:
    from mcap.writer import Writer

    inner = tmp_path / "ros2_0.mcap"  # the file of a ROS 2 bag, without its folder's metadata.yaml
    with open(inner, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="rosbag2")
        sid = w.register_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"std_msgs/Header header\nfloat32[] ranges")
        cid = w.register_channel("/scan", "cdr", sid)
        for i in range(3):
            w.add_message(cid, log_time=T0 + i * 100 * MS, publish_time=T0 + i * 100 * MS, data=bytes(40))
        w.finish()
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    res = run(str(inner), str(fake))
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith(f"peopleflow inspect: {inner}: an MCAP file but not a peopleflow capture")
    assert "metadata.yaml" in lines[0]  # a ROS 2 bag is read from its folder
    assert lines[1] == f"peopleflow inspect: {fake}: not an MCAP file (bad magic); {NOT_A_LOG}"


def test_inspect_files_that_are_not_logs_are_one_line_each(tmp_path: Path) -> None:
    import random
    import struct
    import zlib

    from recorder_util import write_site

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))

    png = tmp_path / "map.png"
    pixels = zlib.compress(b"".join(b"\x00" + b"\xff\x00\x00" * 16 for _ in range(16)))
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 16, 16, 8, 2, 0, 0, 0))
                    + chunk(b"IDAT", pixels) + chunk(b"IEND", b""))
    noise = tmp_path / "noise.bin"
    noise.write_bytes(random.Random(3).randbytes(200_000))
    site = write_site(tmp_path, "hall", sensors=("sick", "hokuyo"))
    commented = tmp_path / "commented.toml"  # a leading comment: sniffed as CARMEN, no scan in it
    commented.write_text("# the hall\n" + site.read_text())
    other_csv = tmp_path / "people.csv"
    other_csv.write_text("t,x,y\n" + "".join(f"{i}.5,{i},2.0\n" for i in range(200)))
    good = tmp_path / "ok.csv"
    good.write_text("".join(sick_line(1375192800041 + 20 * i, 1000) + "\n" for i in range(3)))
    bad_files = [png, noise, site, commented, other_csv]
    res = run(str(png), str(good), str(noise), str(site), str(commented), str(other_csv))
    assert res.returncode == 2
    (row,) = table(res.stdout)  # the good one is still shown
    assert (row["log"], row["scans"]) == (str(good), "3")
    lines = res.stderr.splitlines()
    assert len(lines) == len(bad_files), res.stderr  # one line per file, never one per line
    for f, line in zip(bad_files, lines, strict=True):
        assert line.startswith(f"peopleflow inspect: {f}: {NOT_A_LOG}"), line

    alone = run(str(png))
    assert alone.returncode == 2 and alone.stdout == ""
    assert len(alone.stderr.splitlines()) == 1 and str(png) in alone.stderr and NOT_A_LOG in alone.stderr


def test_inspect_bad_lines_among_good_ones_are_reported_one_per_line(tmp_path: Path) -> None:
    log = tmp_path / "SICK.csv"
    lines = [sick_line(1375192800041 + 20 * i, 1000 + i) for i in range(6)]
    lines[0] = lines[0][:2000]  # a cut first line: reported although no scan came before it
    lines[3] = lines[3].replace(";1003;", ";x;", 1)
    log.write_text("\n".join(lines) + "\n")
    # 19 bad lines before the first scan: still a log; 20: not a log (the threshold), one line
    nineteen, twenty = tmp_path / "nineteen.csv", tmp_path / "twenty.csv"
    good = [sick_line(1375192800041 + 20 * i, 1000) for i in range(3)]
    nineteen.write_text("\n".join(["1;2;3"] * 19 + good) + "\n")
    twenty.write_text("\n".join(["1;2;3"] * 20 + good) + "\n")
    res = run(str(log), str(nineteen), str(twenty))
    assert res.returncode == 2
    rows = table(res.stdout)
    assert [(r["log"], r["scans"], r["bad"]) for r in rows] == [(str(log), "4", "2"), (str(nineteen), "3", "19")]
    assert rows[0]["span_ms"] == "80.000"  # lines 2, 3, 5, 6
    err = res.stderr.splitlines()
    assert err[0] == f"{log}:1: expected 1103 or 1082 fields, got {lines[0].count(';') + 1}"
    assert err[1].startswith(f"{log}:4: ")
    assert err[2:21] == [f"{nineteen}:{i}: expected 1103 or 1082 fields, got 3" for i in range(1, 20)]
    assert err[21:] == [f"peopleflow inspect: {twenty}: {NOT_A_LOG}: its first 20 non-empty lines do not read as "
                        "SICK CSV (line 1: expected 1103 or 1082 fields, got 3)"]


def test_inspect_empty_files_are_one_line_and_status_2(tmp_path: Path) -> None:
    from peopleflow.io.mcap_writer import CaptureWriter

    empty, blank = tmp_path / "empty.csv", tmp_path / "blank.txt"
    empty.write_bytes(b"")
    blank.write_text("\n  \n\n")
    with CaptureWriter(tmp_path / "cap"):
        pass  # a recorder that got nothing
    cap = tmp_path / "cap" / "capture.mcap"
    res = run(str(empty), str(blank), str(cap))
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.splitlines() == [
        f"peopleflow inspect: {empty}: empty: no scans",
        f"peopleflow inspect: {blank}: empty: no scans",
        f"peopleflow inspect: {cap}: a peopleflow capture with no messages: no scans",
    ]
    helptext = subprocess.run([*peopleflow(), "inspect", "--help"], capture_output=True, text=True, timeout=60).stdout
    assert 'empty: no scans' in helptext and "exit status" in helptext and "capture" in helptext
