"""Closed-loop person following in the simulated corridor, over many seeds.

Each seed: `robot_scene.follow_corridor(seed)` (a target 2.5 m ahead walking a route
with turns and stops, the crowd crossing between), driven by peopleflow's stages and the
follower (sim/closed_loop.py) until the target leaves or `--duration` ends. Prints per
seed and in total: the fraction of time the true distance is within 2.5 +- 0.5 m,
collisions, frames on which the target track was someone else (switch), lost time.

    .venv/bin/python tools/follow_sim.py [--seeds 20] [--duration 60] [--detector patterns|segments|boosted]
                                         [--crowd F] [--camera]

--camera: the robot has a stereo camera too (sim/camera_model.py): the tracks get the body
and face sizes the vision stage would measure, and the follower recognises its target by them.
--identity truth: a diagnostic bound. The follower is told which track is the target (the
one nearest the true target, within 0.5 m, as of the frame before) and keeps everything
else (the law, the obstacles, coasting and search while the target has no track): what
the tracks and the control allow with a perfect identity.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from peopleflow import jit

jit.configure_cache()

from peopleflow.algorithms.follower import Follower  # noqa: E402
from peopleflow.sim.closed_loop import run_follow  # noqa: E402
from peopleflow.sim.robot_scene import follow_corridor  # noqa: E402


class TruthIdentity(Follower):
    """The follower with its identity from the truth: its target is the track nearest the true
    target (within 0.5 m) of the frame before; none there: as if unseen (coast, then search)."""

    def __init__(self) -> None:
        super().__init__()
        self.truth_xy: tuple[float, float] | None = None

    def see(self, truth: dict) -> None:
        is_t = truth["target"]
        self.truth_xy = (float(truth["x"][is_t][0]), float(truth["y"][is_t][0])) if is_t.any() else None

    def _identify(self, t_ns, tracks, pose, people=None):  # noqa: ANN001, ANN202 - Follower's own signature
        if self.truth_xy is None or not tracks:
            return None
        tx, ty = self.truth_xy
        best = min(tracks, key=lambda t: math.hypot(t.x - tx, t.y - ty))
        if math.hypot(best.x - tx, best.y - ty) > 0.5:
            return None
        self.target = self._remember(best, t_ns, pose, set())
        return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds at most per seed (default 60)")
    ap.add_argument("--detector", default=None, choices=("patterns", "segments", "boosted"),
                    help="default: a robot site's (patterns)")
    ap.add_argument("--crowd", type=float, default=1.0, help="factor on the arrival rate")
    ap.add_argument("--camera", action="store_true", help="a stereo camera beside the laser (appearance features)")
    ap.add_argument("--identity", choices=("follower", "truth"), default="follower",
                    help="who says which track is the target (truth: a diagnostic bound)")
    args = ap.parse_args(argv)
    results = []
    for seed in range(args.seeds):
        t0 = time.monotonic()
        follower, on_truth = (TruthIdentity(), None) if args.identity == "truth" else (None, None)
        if follower is not None:
            on_truth = follower.see
        r = run_follow(follow_corridor(seed, crowd=args.crowd), args.duration, seed=seed, detector=args.detector,
                       camera=args.camera, follower=follower, on_truth=on_truth)
        results.append(r)
        span = r.frames and (r.followed_s + r.lost_s)
        print(f"seed {seed:3d}: in band {r.in_band:5.2f}  mean dist {r.mean_distance:5.2f} m  collisions "
              f"{r.collisions_people} people ({r.collisions_people_at_rest} at rest) / {r.collisions_obstacles} obstacles  wrong-target frames "
              f"{r.wrong_frames:4d}  lost {r.lost_s:5.1f} of {span:5.1f} s  ({time.monotonic() - t0:.1f} s)", flush=True)
    band = np.array([r.in_band for r in results])
    print()
    print(f"{len(results)} runs: in band mean {np.nanmean(band):.3f} (median {np.nanmedian(band):.3f}); "
          f"collisions with people {sum(r.collisions_people for r in results)} "
          f"({sum(r.collisions_people_at_rest for r in results)} of them with the robot at rest), obstacles "
          f"{sum(r.collisions_obstacles for r in results)}; runs with a switch {sum(r.switched for r in results)}; "
          f"lost {sum(r.lost_s for r in results):.1f} s of {sum(r.lost_s + r.followed_s for r in results):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
