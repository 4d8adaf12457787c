"""`peopleflow eval`: score a run's tracks (and events, detections) against ground truth.

    peopleflow eval --tracks out/tracks.csv --truth truth/tracks.csv \\
        [--events out/events.csv --truth-events truth/events.csv] \\
        [--detections out/detections.csv] [--threshold 0.5]

Prints CLEAR-MOT (MOTA, MOTP, ID switches, false positives, misses) at the distance
threshold, walk/stop state accuracy over the matches, detection precision / recall /
AP, and event F1 (per event and enter+exit) with a time tolerance. Exit status 2 when
a file is missing or unusable.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import evaluation as ev


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tracks", required=True, type=Path, help="tracks.csv of the run")
    p.add_argument("--truth", required=True, type=Path, help="truth tracks (same format)")
    p.add_argument("--events", type=Path, help="events.csv of the run")
    p.add_argument("--truth-events", type=Path, help="truth events (same format)")
    p.add_argument("--detections", type=Path, help="detections.csv of the run (scored against --truth)")
    p.add_argument("--threshold", type=float, default=0.5, help="match distance in metres (default 0.5)")
    p.add_argument("--time-tol-ms", type=float, default=20.0, help="frames this close in time are one frame")
    p.add_argument("--event-tol-s", type=float, default=2.0, help="time tolerance of an event match (default 2 s)")


def main(args: argparse.Namespace) -> int:
    for f in (args.tracks, args.truth, args.events, args.truth_events, args.detections):
        if f is not None and not f.exists():
            print(f"peopleflow eval: {f}: file not found", file=sys.stderr)
            return 2
    if (args.events is None) != (args.truth_events is None):
        print("peopleflow eval: --events and --truth-events go together", file=sys.stderr)
        return 2
    try:
        truth = ev.read_tracks(args.truth)
        hyp = ev.read_tracks(args.tracks)
        mot = ev.clear_mot(truth, hyp, args.threshold, args.time_tol_ms)
        print(f"CLEAR-MOT at {args.threshold:g} m over {mot.frames} frames, {mot.gt} truth objects "
              f"({mot.truth_ids} people, {mot.hyp_ids} track ids)")
        print(f"  MOTA {mot.mota:.4f}  MOTP {mot.motp:.4f} m  ID switches {mot.id_switches}  "
              f"false positives {mot.false_positives}  misses {mot.misses}  fragments {mot.fragments}  "
              f"mostly tracked {mot.mostly_tracked}/{mot.truth_ids}")
        print(f"  walk/stop state accuracy {mot.state_accuracy:.4f} over {mot.state_total} matches")
        if any(o.beams is not None for objs in truth.values() for o in objs):
            hidden = ev.mark_visible(truth)
            vis = ev.clear_mot(truth, hyp, args.threshold, args.time_tol_ms)
            print(f"visible truth only ({hidden} rows of people no sensor saw within 0.5 s are don't-care):")
            print(f"  MOTA {vis.mota:.4f}  MOTP {vis.motp:.4f} m  ID switches {vis.id_switches}  "
                  f"false positives {vis.false_positives}  misses {vis.misses}")
        if args.detections is not None:
            det = ev.detection_ap(truth, ev.read_detections(args.detections), args.threshold, args.time_tol_ms)
            print(f"detections: precision {det.precision:.4f}  recall {det.recall:.4f}  AP {det.ap:.4f}  "
                  f"({det.detections} detections, {det.gt} truth objects)")
        if args.events is not None:
            es = ev.event_scores(ev.read_events(args.truth_events), ev.read_events(args.events), args.event_tol_s * 1e3)
            print(f"events (tolerance {args.event_tol_s:g} s): enter/exit F1 {es.f1(('enter', 'exit')):.4f}  "
                  f"walk/stop F1 {es.f1(('walk', 'stop')):.4f}")
            for k, (tp, fp, fn) in sorted(es.per_event.items()):
                print(f"  {k:<6} tp {tp:4d}  fp {fp:4d}  fn {fn:4d}  F1 {es.f1((k,)):.4f}")
    except (ValueError, OSError) as e:
        print(f"peopleflow eval: {e}", file=sys.stderr)
        return 2
    return 0
