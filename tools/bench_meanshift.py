"""Mean shift on a busy frame: peopleflow's compiled version against scikit-learn's.

    .venv/bin/python tools/bench_meanshift.py [--people 40 60 80] [--repeat 5]

Builds fused frames like a busy hall (N people, two legs each, 4-25 points per leg),
clusters them with the leg bandwidth, and prints the median time of each, the speed-up,
and the agreement (adjusted Rand index, cluster counts), against the 40 ms frame
period of a 25 Hz SICK (the simulated hall's frames hold ~50 points, 3 people ~100): a
busy frame (60 people, ~1,700 points) should take a few ms, well inside it. This is where
that speed is checked, not in the tests (whose wall clock measures the machine's load).
The kernel is loaded (or compiled) before anything is timed.

Then the --fast case, on the fused frames of --hall-seconds of the simulated hall (two
sensors, the real detectors and fusion): one mean_shift call per frame against one
mean_shift_groups call per batch of --frames frames (what fusion does), per frame.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from peopleflow import jit

jit.configure_cache()  # before the kernels' modules import numba
from peopleflow.algorithms.meanshift import mean_shift, mean_shift_groups, warm_up  # noqa: E402
from peopleflow.algorithms.people import ClusterParams  # noqa: E402

FRAME_S = 0.040  # a 25 Hz SICK's frame period


def busy_frame(people: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([0, -19], [6, 0], (people, 2))
    legs = np.concatenate([centres + [0.15, 0], centres - [0.15, 0]])
    return np.concatenate([c + rng.normal(0, 0.03, (int(rng.integers(4, 25)), 2)) for c in legs])


def hall_frames(seconds: float, seed: int = 3) -> list[np.ndarray]:
    """The fused points of each frame of a simulated hall (true calibration, fitted backgrounds)."""
    from eval_sim import chain_for
    from peopleflow.sim import presets
    from peopleflow.sim.simulate import simulate

    res = simulate(presets.get("hall"), seconds, seed)
    chain = chain_for(res)
    order = sorted((chain.stages[sid].t_ref(sc.stamp_ns), sid, i) for sid, lst in res.scans.items() for i, sc in enumerate(lst))
    out = []
    for _, sid, i in order:
        sc = res.scans[sid][i]
        sp, _ = chain.stages[sid].process(sc.stamp_ns, sc.ranges, sc.angle_min, sc.angle_increment, i)
        chain.fusion.fuser.add(sp)
        out.extend(fr.points for fr in chain.fusion.fuser.poll())
    return out


def timed(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--people", type=int, nargs="+", default=[3, 8, 20, 40, 60, 80])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frames", type=int, default=64, help="frames in one batch (fusion's CLUSTER_BATCH)")
    ap.add_argument("--hall-seconds", type=float, default=120.0, help="simulated hall for the batch comparison")
    args = ap.parse_args(argv)
    from sklearn.cluster import MeanShift
    from sklearn.metrics import adjusted_rand_score

    h = ClusterParams().leg_bandwidth_m
    t = time.perf_counter()
    warm_up()
    print(f"kernel loaded (compiled the first time on a machine) in {time.perf_counter() - t:.2f} s")
    print(f"bandwidth {h} m; frame period 40 ms (SICK at 25 Hz)")
    print(f"{'people':>6} {'points':>6} {'ours ms':>8} {'of frame':>8} {'sklearn ms':>10} {'speed-up':>8} {'ARI':>6} "
          f"{'clusters':>12}")
    for n in args.people:
        pts = busy_frame(n)
        ours = timed(lambda pts=pts: mean_shift(pts, h), args.repeat)
        sk = timed(lambda pts=pts: MeanShift(bandwidth=h).fit(pts), max(1, args.repeat // 2))
        labels, centres = mean_shift(pts, h)
        ref = MeanShift(bandwidth=h).fit(pts)
        ari = adjusted_rand_score(ref.labels_, labels)
        print(f"{n:>6} {len(pts):>6} {ours * 1e3:8.2f} {ours / FRAME_S:8.1%} {sk * 1e3:10.1f} {sk / ours:7.0f}x "
              f"{ari:6.3f} "
              f"{len(centres):>5}/{len(ref.cluster_centers_):<6}")
    frames = [f for f in hall_frames(args.hall_seconds) if len(f)]
    batches = [frames[i:i + args.frames] for i in range(0, len(frames), args.frames)]
    stacked = [(np.concatenate(b), np.concatenate([np.full(len(f), i) for i, f in enumerate(b)])) for b in batches]
    one = timed(lambda: [mean_shift(f, h) for f in frames], 1) / len(frames)
    grouped = timed(lambda: [mean_shift_groups(pts, grp, h) for pts, grp in stacked], 1) / len(frames)
    same = 0
    for b, (pts, grp) in zip(batches, stacked, strict=True):
        cgroup = mean_shift_groups(pts, grp, h)[2]
        same += sum(len(mean_shift(f, h)[1]) == int((cgroup == i).sum()) for i, f in enumerate(b))
    print(f"simulated hall, {len(frames)} fused frames ({np.mean([len(f) for f in frames]):.0f} points each): "
          f"one call per frame {one * 1e3:.3f} ms/frame, grouped calls of {args.frames} frames "
          f"{grouped * 1e3:.3f} ms/frame ({one / grouped:.1f}x); same cluster count in {same}/{len(frames)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
