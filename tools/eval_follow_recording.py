#!/usr/bin/env python3
"""Following, scored as the held-out robot recordings are: `run --follow` on a recording.

    .venv/bin/python tools/eval_follow_recording.py [--seeds 10] [--duration 60] [--crowd 1.0]
                                                    [--follower ours|baseline] [--keep DIR]

The held-out check runs `peopleflow run SITE --follow` on a real recording of a robot
that followed a person, and asks for the target (target.csv) within 0.5 m of the
labelled person on >= 99 % of labelled scans and no switch to another track while the
person is in view. Here each seed records such a run in the simulator: the follow
corridor (robot_scene.follow_corridor: the person walks a route with turns and stops,
the crowd crosses between), the robot driven as a teleoperator would, after the true
person (sim/robot_bag.py writes the bag, the site file and the truth). Then the chain
replays the bag with the follower, exactly as `run --fast --follow`, and the target is
scored on the scans where the person is labelled (seen by the laser within 0.5 s:
evaluation.mark_visible). The follower's commands drive nothing here: this scores the
target's choice and identity on recorded tracks, not the control (tools/follow_sim.py
does the closed loop).

--follower baseline: the issue's reference follower: the contract's first target, kept by
its track id, and when that track ends the nearest person ahead (+-30 deg, 0.5-4 m).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from functools import partial
from pathlib import Path

from peopleflow import evaluation as ev
from peopleflow import jit

jit.configure_cache()

from peopleflow.algorithms.follower import FollowerParams, path_clearance  # noqa: E402
from peopleflow.chain import Chain, records_of_site  # noqa: E402
from peopleflow.config import load_site  # noqa: E402
from peopleflow.sim.closed_loop import scan_points  # noqa: E402
from peopleflow.sim.robot_bag import write_frames  # noqa: E402
from peopleflow.sim.robot_scene import follow_corridor  # noqa: E402
from peopleflow.sim.robot_sim import iter_robot_simulation  # noqa: E402

ON_PERSON_M = 0.5


def record(seed: int, duration_s: float, crowd: float, out: Path) -> tuple[Path, int]:
    """A recording of the robot driven after the true target (a teleoperator's view: 2.5 m
    behind, stopping for what is in its path); returns the site file and the target's id."""
    rs = follow_corridor(seed, crowd=crowd)
    p = FollowerParams()
    seen: dict = {}

    def teleoperator(_t: float, scan, _odom) -> tuple[float, float]:  # noqa: ANN001
        tr = seen.get("truth")
        if tr is None or not tr["target"].any():
            return 0.0, 0.0
        x, y = float(tr["x"][tr["target"]][0]), float(tr["y"][tr["target"]][0])
        r, b = math.hypot(x, y), math.atan2(y, x)
        v = max(0.0, min(1.0, 0.9 * (r - 2.5))) * max(0.0, math.cos(b))
        if path_clearance(scan_points(scan), p.robot_half_width_m, (x, y), p.target_clearance_m,
                          p.footprint_front_m) < 0.8:
            v = 0.0
        return v, max(-1.0, min(1.0, 1.5 * b))

    target_pid: dict = {}

    def frames():  # noqa: ANN202
        for fr in iter_robot_simulation(rs, duration_s, seed, teleoperator):
            seen["truth"] = fr.truth
            if fr.truth["target"].any():
                target_pid["pid"] = int(fr.truth["pid"][fr.truth["target"]][0])
            elif "pid" in target_pid:
                return  # the person has left the corridor
            yield fr

    site = write_frames(rs, frames(), out, f"follow recording, seed {seed}", meta={"seed": seed})
    (out / "truth" / "target.json").write_text(json.dumps({"track_id": target_pid["pid"]}) + "\n")
    return site, target_pid["pid"]


def baseline_targets(chain: Chain) -> ev.Frames:
    """The issue's reference: the contract's first target kept by id, the nearest person ahead
    when its track ends."""
    p = FollowerParams()
    frames: ev.Frames = {}
    for r in chain.tracks:
        frames.setdefault(float(r.t_ms), []).append(ev.Obj(int(r.track_id), float(r.sx), float(r.sy)))
    out: ev.Frames = {}
    held = None
    for t in sorted(frames):
        mine = [o for o in frames[t] if o.id == held]
        if not mine:
            ahead = [o for o in frames[t] if abs(math.atan2(o.y, o.x)) <= p.pick_bearing_rad
                     and p.pick_min_m <= math.hypot(o.x, o.y) <= p.pick_max_m]
            mine = sorted(ahead, key=lambda o: math.hypot(o.x, o.y))[:1]
        if mine:
            held = mine[0].id
            out[t] = mine
    return out


def run_seed(seed: int, duration_s: float, crowd: float, follower: str, root: Path) -> tuple[int, ev.TargetScore]:
    """Record one seed, replay it with the follower and score the target."""
    folder = root / f"seed{seed}"
    site_path, pid = record(seed, duration_s, crowd, folder)
    site = load_site(site_path)
    chain = Chain.from_site(site, calibration={}, follow=follower == "ours")
    chain.replay(records_of_site(site)).finish()
    if follower == "ours":
        chain.write_csvs(folder / "run")
        target = ev.read_target(folder / "run" / "target.csv")
    else:
        target = baseline_targets(chain)
    truth = ev.read_tracks(folder / "truth" / "tracks.csv")
    ev.mark_visible(truth)
    person = {t: [o for o in objs if o.id == pid] for t, objs in truth.items()}
    others = {t: [o for o in objs if o.id != pid] for t, objs in truth.items()}
    return seed, ev.score_target(person, target, ON_PERSON_M, others)


def line(name: object, s: ev.TargetScore) -> str:
    n = max(s.labelled, 1)
    return f"{name!s:>4} {s.labelled:8d} {s.held / n:6.3f} {s.on / n:9.3f} {s.wrong / n:8.3f} {s.switches:8d}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds at most per seed")
    ap.add_argument("--crowd", type=float, default=1.0, help="factor on the crowd's arrival rate")
    ap.add_argument("--follower", choices=("ours", "baseline"), default="ours")
    ap.add_argument("--jobs", type=int, default=1, help="seeds run in parallel (processes)")
    ap.add_argument("--keep", type=Path, help="keep the recordings and the runs' files here")
    args = ap.parse_args(argv)
    print(f"{'seed':>4} {'labelled':>8} {'held':>6} {'on person':>9} {'on other':>8} {'switches':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        run = partial(run_seed, duration_s=args.duration, crowd=args.crowd, follower=args.follower, root=root)
        with ProcessPoolExecutor(args.jobs) as pool:
            per_seed = list(pool.map(run, range(args.seeds)))
        for seed, s in per_seed:
            print(line(seed, s))
        total = sum((s for _, s in per_seed), ev.TargetScore())
        if args.keep:
            (root / "scores.json").write_text(json.dumps(
                {"total": asdict(total), "seeds": [{"seed": k, **asdict(s)} for k, s in per_seed]}, indent=2) + "\n")
    print(line("all", total))
    good = sum(s.on >= 0.99 * s.labelled for _, s in per_seed)
    print(f"on person >= 0.99 in {good} of {len(per_seed)} recordings; "
          f"no switch in {sum(s.switches == 0 for _, s in per_seed)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
