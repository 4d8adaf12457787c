#!/usr/bin/env python3
"""Following on the labelled leg_tracker bags: is the follower's target the labelled person?

    .venv/bin/python tools/eval_follow_bags.py [--bags 1,2,3,4,6,7] [--detector patterns]

Each positive_N_extracted bag (a fixed laser, people in front, their legs labelled in a
+-15 deg window; tools/eval_legbags.py turns the legs into people) runs through the chain
with the follower (`run --fast --follow`). On every scan with a labelled person the target
must be held and within 0.5 m of a labelled person (the held-out check on robot
recordings asks for 99 % of labelled scans); a switch is a change of the target's track id
while a labelled person is in view. The robot does not move here (the laser is fixed), so
this scores the target's choice and identity, not the control.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from eval_legbags import DATA, truth_frames
from peopleflow import evaluation as ev
from peopleflow.chain import Chain, records_of_site
from peopleflow.config import load_site


def follow_bag(bag: Path, detector: str, folder: Path) -> ev.Frames:
    site = folder / f"{bag.stem}.toml"
    site.write_text(f'[site]\nname = "followbag"\n[[sensor]]\nid = "laser"\nmodel = "laserscan"\n'
                    f'source = "rosbag:{bag.resolve()}"\ntopic = "/training_scan"\ndetector = "{detector}"\n')
    s = load_site(site)
    out = folder / bag.stem
    Chain.from_site(s, calibration={}, follow=True).replay(records_of_site(s)).finish().write_csvs(out)
    return ev.read_target(out / "target.csv")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bags", default="1,2,3,4,6,7")
    ap.add_argument("--detector", default="patterns")
    args = ap.parse_args()
    print(f"{'bag':<22} {'labelled':>8} {'held':>6} {'on person':>9} {'switches':>8}")
    total = ev.TargetScore()
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.bags.split(","):
            bag = DATA / f"positive_{n}_extracted.bag"
            if not bag.exists():
                raise SystemExit(f"{bag}: not found (the leg_tracker data lives in ../shared/data)")
            # the labels do not say who is who: on any labelled person counts
            s = ev.score_target(truth_frames(bag), follow_bag(bag, args.detector, Path(tmp)), 0.5)
            total += s
            print(line(bag.stem, s))
    print(line("all", total))
    return 0


def line(name: str, s: ev.TargetScore) -> str:
    n = max(s.labelled, 1)
    return f"{name:<22} {s.labelled:8d} {s.held / n:6.3f} {s.on / n:9.3f} {s.switches:8d}"


if __name__ == "__main__":
    raise SystemExit(main())
