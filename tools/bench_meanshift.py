"""Mean shift on a busy frame: peopleflow's vectorised version against scikit-learn's.

    .venv/bin/python tools/bench_meanshift.py [--people 40 60 80] [--repeat 5]

Builds fused frames like a busy hall (N people, two legs each, 4-25 points per leg),
clusters them with the leg bandwidth, and prints the median time of each, the speed-up,
and the agreement (adjusted Rand index, cluster counts), against the 40 ms frame
period of a 25 Hz SICK. 3 and 8 people (~100-250 points: the simulated hall's frames
hold ~50) take the dense path (meanshift.DENSE_MAX), the busier ones the pair list.

Then the --fast case: --frames small frames (--batch-people people each) clustered one
call per frame against one mean_shift_groups call for all of them (what fusion does with
a batch of frames), per frame.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from peopleflow.algorithms.meanshift import mean_shift, mean_shift_groups
from peopleflow.algorithms.people import ClusterParams


def busy_frame(people: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([0, -19], [6, 0], (people, 2))
    legs = np.concatenate([centres + [0.15, 0], centres - [0.15, 0]])
    return np.concatenate([c + rng.normal(0, 0.03, (int(rng.integers(4, 25)), 2)) for c in legs])


def timed(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--people", type=int, nargs="+", default=[3, 8, 20, 40, 80])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frames", type=int, default=64, help="frames in one batch (fusion's CLUSTER_BATCH)")
    ap.add_argument("--batch-people", type=int, default=3, help="people per frame of the batch")
    args = ap.parse_args(argv)
    from sklearn.cluster import MeanShift
    from sklearn.metrics import adjusted_rand_score

    h = ClusterParams().leg_bandwidth_m
    print(f"bandwidth {h} m; frame period 40 ms (SICK at 25 Hz)")
    print(f"{'people':>6} {'points':>6} {'ours ms':>8} {'sklearn ms':>10} {'speed-up':>8} {'ARI':>6} {'clusters':>12}")
    for n in args.people:
        pts = busy_frame(n)
        ours = timed(lambda pts=pts: mean_shift(pts, h), args.repeat)
        sk = timed(lambda pts=pts: MeanShift(bandwidth=h).fit(pts), max(1, args.repeat // 2))
        labels, centres = mean_shift(pts, h)
        ref = MeanShift(bandwidth=h).fit(pts)
        ari = adjusted_rand_score(ref.labels_, labels)
        print(f"{n:>6} {len(pts):>6} {ours * 1e3:8.2f} {sk * 1e3:10.1f} {sk / ours:7.0f}x {ari:6.3f} "
              f"{len(centres):>5}/{len(ref.cluster_centers_):<6}")
    frames = [busy_frame(args.batch_people, seed) for seed in range(args.frames)]
    group = np.concatenate([np.full(len(f), i) for i, f in enumerate(frames)])
    stacked = np.concatenate(frames)
    one = timed(lambda: [mean_shift(f, h) for f in frames], args.repeat) / len(frames)
    grouped = timed(lambda: mean_shift_groups(stacked, group, h), args.repeat) / len(frames)
    _, _, cgroup = mean_shift_groups(stacked, group, h)
    same = sum(len(mean_shift(f, h)[1]) == int((cgroup == i).sum()) for i, f in enumerate(frames))
    print(f"{args.frames} frames of {args.batch_people} people ({len(stacked) / len(frames):.0f} points each): "
          f"one call per frame {one * 1e3:.3f} ms/frame, one grouped call {grouped * 1e3:.3f} ms/frame "
          f"({one / grouped:.1f}x); same cluster count in {same}/{len(frames)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
