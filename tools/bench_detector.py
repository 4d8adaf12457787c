"""Scans per second of the boosted leg detector beside the segment detector, on one core.

    .venv/bin/python tools/bench_detector.py [--seconds 20] [--repeat 7] [--model MODEL.json]

The scans are the simulated hall's SICK LMS1xx scans (1,081 beams over 270 degrees, a
hall with people walking), and the same scans cut up by no-return beams and noise (a
cluttered scan of ~90 segments, a hard case for per-segment work). Each detector runs
over all of them, scan by scan as a live sensor's are, `--repeat` times; the best pass
counts (the machine's other load only ever slows a pass down). Also printed: what the
boosted detector's time goes to (segmentation and the 14 features compiled, the same in
numpy, the stumps' scores), and the segments per scan. One thread (BLAS threads 1;
`--pin CORE` also pins the process to that core, which on a shared machine only helps
when that core is idle). The compiled features are loaded before anything is timed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from peopleflow import jit  # noqa: E402

jit.configure_cache()  # before the kernels' modules import numba
from peopleflow.algorithms import leg_features as lf  # noqa: E402
from peopleflow.algorithms.detectors import BoostedDetector, SegmentDetector  # noqa: E402


def hall_scans(seconds: float, seed: int = 1) -> tuple[list[np.ndarray], np.ndarray]:
    from peopleflow.sim import presets
    from peopleflow.sim.simulate import simulate

    res = simulate(presets.get("hall"), seconds, seed)
    for scans in res.scans.values():
        if scans and len(scans[0].ranges) == 1081:
            s0 = scans[0]
            angles = s0.angle_min + s0.angle_increment * np.arange(1081)
            return [np.asarray(s.ranges, dtype=np.float32) for s in scans], angles
    raise SystemExit("the simulated hall has no 1,081-beam sensor")


def cluttered(scans: list[np.ndarray], seed: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for r in scans:
        c = r.copy()
        c[rng.random(len(c)) < 0.05] = np.nan
        jitter = rng.random(len(c)) < 0.05
        c[jitter] += rng.normal(0, 0.5, int(jitter.sum())).astype(np.float32)
        out.append(c)
    return out


def best_rate(fn, scans, angles, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for r in scans:
            fn(r, angles)
        best = min(best, time.perf_counter() - t)
    return len(scans) / best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="of the simulated hall (25 Hz: 500 scans)")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--model", help="leg model (default: the shipped one)")
    ap.add_argument("--pin", type=int, metavar="CORE", help="pin the process to this core")
    args = ap.parse_args(argv)
    if args.pin is not None:
        os.sched_setaffinity(0, {args.pin})
    scans, angles = hall_scans(args.seconds)
    boosted = BoostedDetector(args.model)  # loads the compiled features
    segments = SegmentDetector()
    unit = lf.unit_vectors(angles)
    model = boosted.model
    print(f"{len(scans)} scans of 1,081 beams (simulated hall, {args.seconds:g} s); model: "
          f"{len(model.stump_feature)} stumps over {len(model.feature_names)} features; best of {args.repeat} passes, one thread")
    print(f"{'scans':10s}  {'segments/scan':>13s}  {'boosted scans/s':>15s}  {'segments scans/s':>16s}  "
          f"{'features us':>11s}  {'numpy us':>8s}  {'stumps us':>9s}")
    for name, ss in (("hall", scans), ("cluttered", cluttered(scans))):
        for r in ss[:5]:  # warm every path once
            boosted.detect(r, angles)
            segments.detect(r, angles)
        per = [lf.scan_features(r, angles, unit=unit)[1] for r in ss]
        nseg = float(np.mean([len(x) for x in per]))
        b = best_rate(boosted.detect, ss, angles, args.repeat)
        s = best_rate(segments.detect, ss, angles, args.repeat)
        f = best_rate(lambda r, a: lf.scan_features(r, a, unit=unit), ss, angles, args.repeat)
        few = ss[: max(20, len(ss) // 10)]
        n = best_rate(lambda r, a: lf.segment_features(lf.split_segments(r, a), r), few, angles, max(2, args.repeat // 2))
        t = best_rate(lambda x, a: model.decision_function(x), per, angles, args.repeat)
        print(f"{name:10s}  {nseg:13.1f}  {b:15,.0f}  {s:16,.0f}  {1e6 / f:11.1f}  {1e6 / n:8.1f}  {1e6 / t:9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
