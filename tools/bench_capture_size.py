"""Capture size on the simulated hall: the old default, today's default and `[recorder] compact = true`.

    .venv/bin/python tools/bench_capture_size.py [--minutes 5] [--zstd-level 3] [--levels 3 6 9]

Simulates the hall (two sensors: a 25 Hz SICK of 1,081 beams, a 10 Hz Hokuyo of 721,
its crowd; `--crowd` scales it), then runs `peopleflow run SITE --out OUT --fast` with

    old default   float32 scans + 5 Hz JSON scan mirrors   (foxglove_scan_hz = 5: before compact captures)
    default       float32 scans, no scan mirror             (today's default; the contract's capture)
    compact       compact = true: scans as delta-coded integer mm and tracks as integer
                  columns where lossless; detections without fused points and free space;
                  no foreground and no Foxglove channels (io/scan_layout.py)

and prints per channel group (scans, foxglove scan mirror, foxglove tf + people,
detections, tracks, foreground, other) the compressed MB, the file's total, MB per hour
and per day, the ratio to the old default, and the recorder's CPU seconds (from the run
summary), all extrapolated to 30 minutes; the compact run's groups of what it leaves out
are 0. A group's size is its messages compressed alone in 1 MiB chunks at the run's zstd
level (an estimate: chunks mix channels); `records` is what the file holds beyond that
(message headers, indexes, the mixing). The detections group is split below the table
into the detection lists and the fused points and free space (what compact leaves out).

`--zstd-level` sets every run's level (default: the recorder's own, 1 under --fast, 3
live); `--levels` adds compact runs at those levels (bytes and recorder CPU per level).
Every compact capture's scans and tracks are checked to read back bit for bit as the
default's, and its exported CSVs (`peopleflow export --out`) to be the default run's. Then
the recorder alone records the default run's messages in this process under each
configuration (no bus; CPU s of all its threads, best of 3: the runs' own `cpu_s` moves
with the machine's load), and the default run's scans are re-coded in each layout
(float32, uint16 mm, int16 differences, zigzag differences in byte planes) to give bytes
per scan per layout and zstd level.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import numpy as np  # noqa: E402
import zstandard  # noqa: E402

from busutil import free_port  # noqa: E402
from peopleflow import messages  # noqa: E402
from peopleflow.io import scan_layout  # noqa: E402
from peopleflow.io.capture import capture_files, iter_raw, read_sensor_scans  # noqa: E402

PEOPLEFLOW = [sys.executable, "-m", "peopleflow.cli"]
GROUPS = ("scans", "foxglove scans", "foxglove tf+people", "detections", "tracks", "foreground", "other")
SECONDS_30MIN = 1800.0


def group_of(topic: str) -> str:
    if topic.startswith("foxglove/scan/"):
        return "foxglove scans"
    if topic.startswith("foxglove/"):
        return "foxglove tf+people"
    rel = topic.split("/", 2)[-1]
    if rel.startswith("sensor/") and rel.endswith("/scan"):
        return "scans"
    if rel.startswith("sensor/") and rel.endswith("/foreground"):
        return "foreground"
    if rel in ("detections", "tracks"):
        return rel
    return "other"


def compressed(payloads: list[bytes], level: int, chunk: int = 1 << 20) -> int:
    cz = zstandard.ZstdCompressor(level=level)
    total, buf = 0, bytearray()
    for p in payloads:
        buf += p
        if len(buf) >= chunk:
            total += len(cz.compress(bytes(buf)))
            buf = bytearray()
    if buf:
        total += len(cz.compress(bytes(buf)))
    return total


def simulate(folder: Path, seconds: float, seed: int, crowd: float) -> Path:
    site = folder / "site.toml"
    if not site.exists():
        subprocess.run([*PEOPLEFLOW, "simulate", "hall", "--duration", str(seconds), "--seed", str(seed),
                        "--crowd", str(crowd), "--include-poses", "--quiet", "--out", str(folder)], check=True)
    return site


def run(site: Path, name: str, recorder: str, out: Path) -> float:
    """`run --fast` of the site with these [recorder] lines; the recorder's CPU seconds."""
    variant = site.with_name(f"site-{name}.toml")
    variant.write_text(site.read_text() + f"\n[recorder]\n{recorder}\n")
    env = dict(os.environ, PEOPLEFLOW_BUS=f"tcp/127.0.0.1:{free_port()}", PYTHONUNBUFFERED="1")
    r = subprocess.run([*PEOPLEFLOW, "run", str(variant), "--out", str(out), "--fast"], env=env,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{name}: run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    m = re.search(r"^  recorder\s+\S+.*?cpu_s=([0-9.]+)", r.stderr, re.M)
    return float(m.group(1)) if m else float("nan")


def groups(out: Path, level: int) -> tuple[dict[str, int], int, dict[str, int]]:
    """Compressed bytes per group, the files' total, messages per group."""
    payloads: dict[str, list[bytes]] = defaultdict(list)
    for m in iter_raw(out, report=None, expand=False):  # as stored
        payloads[group_of(m.topic)].append(m.data)
    sizes = {g: compressed(payloads.get(g, []), level) for g in GROUPS}
    total = sum(p.stat().st_size for p in capture_files(out))
    return sizes, total, {g: len(payloads.get(g, [])) for g in GROUPS}


def layouts(out: Path, levels: list[int]) -> None:
    """Bytes per scan of each layout, per sensor and zstd level, from a capture's scans."""
    by_sensor: dict[str, list[dict]] = defaultdict(list)
    for m in iter_raw(out, report=None):
        if group_of(m.topic) == "scans":
            msg = messages.decode(m.data, check=False)
            by_sensor[msg["sensor"]].append(msg)

    def recoded(msgs: list[dict], coder) -> list[bytes]:
        out = []
        for msg in msgs:
            r = np.frombuffer(msg["ranges"], "<f4").astype(np.float64)
            mm = np.where(np.isnan(r), 0, np.rint(r * 1000)).astype(np.int64)
            d = np.diff(mm, prepend=0)
            rec = {k: v for k, v in msg.items() if k != "ranges"}
            rec["ranges_mm"], rec["layout"] = coder(mm, d), "x"
            out.append(messages.encode(rec, check=False))
        return out

    coders = {
        "uint16 mm": lambda mm, d: mm.astype("<u2").tobytes(),
        "int16 diff": lambda mm, d: d.astype("<i2").tobytes(),
        "zigzag planes (compact)": lambda mm, d: scan_layout.encode_mm(mm)[1],
    }
    print("\nbytes per scan by layout (msgpack message, zstd in 1 MiB chunks of that sensor's scans):")
    print(f"  {'sensor':8} {'beams':>5} {'level':>5} {'float32':>8} " + " ".join(f"{k:>24}" for k in coders))
    for sensor, msgs in sorted(by_sensor.items()):
        variants = {k: recoded(msgs, c) for k, c in coders.items()}
        raw = [messages.encode(m, check=False) for m in msgs]
        beams = len(msgs[0]["ranges"]) // 4
        for lv in levels:
            cells = [f"{compressed(v, lv) / len(msgs):24.0f}" for v in variants.values()]
            print(f"  {sensor:8} {beams:5d} {lv:5d} {compressed(raw, lv) / len(msgs):8.0f} " + " ".join(cells))


def recorder_cpu(site: Path, capture: Path, recorder: str, repeat: int = 3) -> float:
    """CPU seconds (all threads: the zstd worker too) of the recorder alone recording what
    crossed the bus in `capture` with these [recorder] lines, in this process, no bus: the
    best of `repeat` (the runs' own figures move with the machine's load)."""
    from types import SimpleNamespace

    from peopleflow.bus import Keys
    from peopleflow.config import load_site
    from peopleflow.services.recorder import Recorder

    variant = site.with_name("site-cpu.toml")
    variant.write_text(site.read_text() + f"\n[recorder]\n{recorder}\n")
    cfg = load_site(variant)
    prefix = Keys(cfg.name).root + "/"
    batch: list[tuple[str, bytes]] = []
    batches = []
    for m in iter_raw(capture, report=None):  # the payloads as published
        if m.topic.startswith(prefix):
            batch.append((m.topic, m.data))
            if len(batch) == 64:
                batches.append(batch)
                batch = []
    batches.append(batch)
    best = float("inf")
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="bench-rec-") as out:
            ctx = SimpleNamespace(site=cfg, options=SimpleNamespace(fast=True, extra={}, graph="full"),
                                  keys=Keys(cfg.name), count=lambda *a: None, consumed=lambda *a: None,
                                  flush_acks=lambda: None, counters={}, report=lambda line: None)
            t = time.process_time()
            rec = Recorder(ctx, Path(out))
            for b in batches:
                rec.handle(b)
            rec.close()
            best = min(best, time.process_time() - t)
    return best


def same_scans(a: Path, b: Path, sensors: list[str]) -> bool:
    for s in sensors:
        x, y = list(read_sensor_scans(a, s, report=None)), list(read_sensor_scans(b, s, report=None))
        if len(x) != len(y) or any(p.stamp_ns != q.stamp_ns or p.ranges.tobytes() != q.ranges.tobytes()
                                   for p, q in zip(x, y, strict=True)):
            return False
    return True


def same_tracks(a: Path, b: Path) -> bool:
    """The tracks messages of two captures, as their readers give them, byte for byte."""
    def tracks(capture: Path) -> list[bytes]:
        return [m.data for m in iter_raw(capture, report=None) if m.topic.endswith("/tracks")]
    return tracks(a) == tracks(b)


def same_csvs(a: Path, b: Path, folder: Path) -> bool:
    """`peopleflow export --out` of capture b writes capture a's live CSVs."""
    out = folder / f"export-{b.name}"
    subprocess.run([*PEOPLEFLOW, "export", str(b), "--out", str(out)], check=True, capture_output=True)
    return all((a / n).read_bytes() == (out / n).read_bytes() for n in ("tracks.csv", "events.csv", "detections.csv"))


def detections_split(out: Path, level: int) -> tuple[int, int]:
    """Compressed bytes of a capture's detections messages without and with their fused
    points and free space (as the groups are measured)."""
    lists, whole = [], []
    for m in iter_raw(out, report=None):
        if group_of(m.topic) == "detections":
            msg = messages.decode(m.data, check=False)
            whole.append(m.data)
            lists.append(messages.encode({k: v for k, v in msg.items() if k not in scan_layout.TRIMMED["detections"]},
                                         check=False))
    return compressed(lists, level), compressed(whole, level)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="simulated minutes (default 5; 30 = the busy half hour)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--crowd", type=float, default=1.0, help="factor on the hall's arrival rate")
    ap.add_argument("--zstd-level", type=int, default=None, help="every run's zstd level (default: the recorder's, 1 under --fast)")
    ap.add_argument("--levels", type=int, nargs="*", default=[], help="also compact runs at these zstd levels")
    ap.add_argument("--folder", type=Path, default=None, help="keep the simulation and captures here (reused)")
    args = ap.parse_args()
    tmp = None
    if args.folder is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-capture-")
        folder = Path(tmp.name)
    else:
        folder = args.folder
        folder.mkdir(parents=True, exist_ok=True)
    seconds = args.minutes * 60.0
    t = time.monotonic()
    site = simulate(folder / "sim", seconds, args.seed, args.crowd)
    print(f"simulated hall: {args.minutes:g} min, seed {args.seed}, crowd {args.crowd:g} ({time.monotonic() - t:.0f} s)")
    lvl = f"zstd_level = {args.zstd_level}\n" if args.zstd_level is not None else ""
    base_level = args.zstd_level if args.zstd_level is not None else 1
    configs = [("old default", "foxglove_scan_hz = 5\n" + lvl, base_level),
               ("default", lvl, base_level),
               ("compact", "compact = true\n" + lvl, base_level)]
    configs += [(f"compact zstd {lv}", f"compact = true\nzstd_level = {lv}\n", lv) for lv in args.levels]
    scale = SECONDS_30MIN / seconds
    rows = []
    for name, recorder, level in configs:
        out = folder / name.replace(" ", "-")
        t = time.monotonic()
        cpu = run(site, name.replace(" ", "-"), recorder, out)
        sizes, total, counts = groups(out, level)
        rows.append((name, level, cpu, sizes, total, counts, out))
        print(f"  {name}: {total / 1e6:.1f} MB, recorder {cpu:.2f} CPU s ({time.monotonic() - t:.0f} s)")
    old_total = rows[0][4]
    print(f"\nMB per 30 min (x{scale:g} of the {args.minutes:g} simulated minutes), per channel group:")
    head = f"  {'':18} {'zstd':>4} " + " ".join(f"{g:>10}" for g in ("scans", "fox scans", "fox tf+ppl", "detections",
                                                                         "tracks", "foreground", "other", "records"))
    print(head + f" {'total MB':>9} {'MB/hour':>8} {'GB/day':>7} {'vs old':>7} {'rec CPU s':>9}")
    for name, level, cpu, sizes, total, _counts, _out in rows:
        records = total - sum(sizes.values())
        cells = [sizes[g] * scale / 1e6 for g in GROUPS] + [records * scale / 1e6]
        print(f"  {name:18} {level:4d} " + " ".join(f"{c:10.1f}" for c in cells)
              + f" {total * scale / 1e6:9.1f} {total / seconds * 3600 / 1e6:8.1f} {total / seconds * 86400 / 1e9:7.2f}"
              + f" {total / old_total:7.1%} {cpu * scale:9.1f}")
    scans = rows[0][5]["scans"]
    print(f"\n  scans: {scans} in {args.minutes:g} min; bytes per scan (scans group / scans): "
          + ", ".join(f"{name} {sizes['scans'] / max(1, scans):.0f}" for name, _l, _c, sizes, *_ in rows))
    sensors = ["hokuyo", "sick"]  # the hall preset's
    default_out = rows[1][6]
    lists, whole = detections_split(default_out, base_level)
    print(f"  default detections: {lists * scale / 1e6:.1f} MB of detection lists, {(whole - lists) * scale / 1e6:.1f} MB "
          f"of fused points and free space (zstd {base_level}, per 30 min)")
    for name, *_rest, out in rows[2:]:
        checks = {"scans read back bit for bit": same_scans(default_out, out, sensors),
                  "tracks read back byte for byte": same_tracks(default_out, out),
                  "export --out writes the default run's CSVs": same_csvs(default_out, out, folder)}
        print(f"  {name}: " + "; ".join(f"{what}: {'yes' if ok else 'NO'}" for what, ok in checks.items()))
        if not all(checks.values()):
            return 1
    print(f"\nrecorder alone, in this process (no bus), recording the default run's messages: CPU s per 30 min "
          f"(best of 3; x{scale:g})")
    for name, recorder, _level in configs:
        print(f"  {name:18} {recorder_cpu(site, default_out, recorder) * scale:7.1f}")
    layouts(default_out, sorted({base_level, 3, *args.levels}))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
