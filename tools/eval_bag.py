"""Track people in a real recording (no labels) and draw their trajectories over the scans.

    .venv/bin/python tools/eval_bag.py ../shared/data/leg_tracker/demo_stationary_simple_environment.bag \\
        --png /tmp/bag_tracks.png

One fixed laser: the background is fitted on the whole recording (what `peopleflow
calibrate` saves), then the in-process chain (peopleflow.chain, the stages `run` runs) runs in
time order. Prints the track count, track lengths (duration, path length) and the ID
churn (short-lived tracks, tracks per minute); with --png draws the scan points (grey,
every few scans) and each confirmed track in its own colour with its id.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from peopleflow import jit

jit.configure_cache()  # before the kernels' modules import numba

from peopleflow.algorithms.background import fit  # noqa: E402
from peopleflow.algorithms.detectors import make_detector  # noqa: E402
from peopleflow.algorithms.pipeline import Params, SensorCal, SensorStage  # noqa: E402
from peopleflow.chain import Chain, run_scans  # noqa: E402
from peopleflow.io.records import Scan  # noqa: E402
from peopleflow.io.sources import read_log  # noqa: E402


def track_bag(path: str | Path, topic: str | None = None, params: Params | None = None) -> tuple[Chain, list[Scan]]:
    scans = [r for r in read_log(path, topic=topic) if isinstance(r, Scan)]
    if not scans:
        raise SystemExit(f"{path}: no scans")
    params = params or Params()
    s0 = scans[0]
    rmax = float(s0.range_max) if np.isfinite(s0.range_max) and s0.range_max > 0 else 30.0
    bg = fit(np.stack([s.ranges for s in scans]), s0.angle_min, s0.angle_increment, range_max=rmax, unknown_fraction=0.95)
    stage = SensorStage("laser", make_detector("background", params.fusion_table, bg, rmax), SensorCal())
    chain = Chain({"laser": stage}, "laser", (), params)
    run_scans(chain, {"laser": scans})
    return chain, scans


def summary(chain: Chain) -> dict[str, float]:
    by_id: dict[int, list] = defaultdict(list)
    for r in chain.tracks:
        by_id[r.track_id].append(r)
    dur = np.array([(v[-1].t_ms - v[0].t_ms) / 1e3 for v in by_id.values()]) if by_id else np.zeros(0)
    path = np.array([np.hypot(np.diff([r.x for r in v]), np.diff([r.y for r in v])).sum() for v in by_id.values()]) if by_id else np.zeros(0)
    span_min = (chain.tracks[-1].t_ms - chain.tracks[0].t_ms) / 6e4 if chain.tracks else 0.0
    return dict(
        tracks=len(by_id), frames=chain.frames, median_duration_s=float(np.median(dur)) if len(dur) else 0.0,
        max_duration_s=float(dur.max()) if len(dur) else 0.0, median_path_m=float(np.median(path)) if len(path) else 0.0,
        short_tracks=int((dur < 2.0).sum()), tracks_per_min=len(by_id) / span_min if span_min else 0.0,
        events=len(chain.events),
    )


def plot(chain: Chain, scans: list[Scan], png: str | Path, every: int = 10) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9))
    for s in scans[::every]:
        a = s.angle_min + s.angle_increment * np.arange(len(s.ranges))
        ok = np.isfinite(s.ranges)
        ax.plot(s.ranges[ok] * np.cos(a[ok]), s.ranges[ok] * np.sin(a[ok]), ",", color="0.6")
    by_id: dict[int, list] = defaultdict(list)
    for r in chain.tracks:
        by_id[r.track_id].append((r.x, r.y))
    cmap = plt.get_cmap("tab20")
    for k, (tid, pts) in enumerate(sorted(by_id.items())):
        p = np.array(pts)
        ax.plot(p[:, 0], p[:, 1], "-", lw=1.5, color=cmap(k % 20))
        ax.plot(p[0, 0], p[0, 1], "o", ms=3, color=cmap(k % 20))
        ax.text(p[-1, 0], p[-1, 1], str(tid), fontsize=8, color=cmap(k % 20))
    ax.plot(0, 0, "k^", ms=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, sensor frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{len(by_id)} tracks over {len(scans)} scans (grey: every {every}th scan)")
    fig.savefig(png, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bag")
    ap.add_argument("--topic")
    ap.add_argument("--png")
    args = ap.parse_args(argv)
    chain, scans = track_bag(args.bag, args.topic)
    s = summary(chain)
    print(f"{args.bag}: {len(scans)} scans, {s['frames']} frames")
    print(f"tracks {s['tracks']}  median duration {s['median_duration_s']:.1f} s  longest {s['max_duration_s']:.1f} s  "
          f"median path {s['median_path_m']:.1f} m  short (<2 s) {s['short_tracks']}  tracks/min {s['tracks_per_min']:.1f}")
    if args.png:
        plot(chain, scans, args.png)
        print(f"plot: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
