"""Score the detection-and-tracking chain on simulated halls with ground truth.

Simulates several seeds of a preset (default: the crossroads hall, two sensors), runs
the stages of `run` in one process (no bus: peopleflow.chain, fed in
reference-time order, byte for byte what `run --fast` writes) with the true calibration and background
models fitted on each sensor's own scans (what `peopleflow calibrate` saves), and prints
per seed: MOTA / MOTP / ID switches at 0.5 m, enter/exit F1, walk/stop accuracy,
detection AP and the clustering time per frame.

    .venv/bin/python tools/eval_sim.py --seeds 1 2 3 --duration 300
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from peopleflow import jit

jit.configure_cache()  # before the kernels' modules import numba

from peopleflow import evaluation as ev  # noqa: E402
from peopleflow.algorithms.background import fit  # noqa: E402
from peopleflow.algorithms.detectors import make_detector  # noqa: E402
from peopleflow.algorithms.pipeline import Params, SensorCal, SensorStage  # noqa: E402
from peopleflow.chain import Chain, run_scans  # noqa: E402
from peopleflow.sim import presets  # noqa: E402
from peopleflow.sim.simulate import SimResult, iter_simulation, sensor_infos, truth_rows  # noqa: E402

OBSERVABLE_S = 0.5  # a truth person counts while some sensor saw them within this time ...
MIN_BEAMS = 3  # ... with at least this many returns in one scan (the contract drops 1-2 point blobs)
# Truth enter/exit happen at the portals' spawn points, out of view at the far end of a hallway:
# up to ~3 s of walking from where a sensor first (or last) sees the person.
EVENT_TOL_MS = 3000.0


def simulate_with_visibility(scenario, duration_s: float, seed: int) -> tuple[SimResult, set[tuple[int, int]]]:
    """simulate(), plus which truth rows are observable: (t_ms, track_id) of people whom
    some sensor's scan hit with MIN_BEAMS returns or more within OBSERVABLE_S (people in
    the hallways out of view, or hidden for long, are "don't care" in MOTAobs; a person
    hidden for a moment still counts, so coasting through occlusions is scored)."""
    res = SimResult(scenario=scenario, duration_s=float(duration_s), seed=seed, sensors=sensor_infos(scenario),
                    portals=list(scenario.portals), world=scenario.world, scans={s.id: [] for s in scenario.sensors})
    seen: dict[int, list[float]] = {}
    for fr in iter_simulation(scenario, duration_s, seed):
        res.scans[fr.sensor].append(fr.scan)
        res.truth_events.extend(fr.events)
        rows, _ = truth_rows(fr)
        res.truth_tracks.extend(rows)
        pids, counts = np.unique(fr.hits[fr.hits > 0], return_counts=True)
        for pid in pids[counts >= MIN_BEAMS]:
            seen.setdefault(int(pid), []).append(fr.t_ns / 1e9)
    obs = set()
    arrays = {pid: np.array(ts) for pid, ts in seen.items()}
    for r in res.truth_tracks:
        ts = arrays.get(r.track_id)
        if ts is None:
            continue
        t = r.t_ms / 1e3  # the reference clock is the true clock in the simulator
        i = int(np.searchsorted(ts, t))
        near = [abs(ts[j] - t) for j in (i - 1, i) if 0 <= j < len(ts)]
        if near and min(near) <= OBSERVABLE_S:
            obs.add((r.t_ms, r.track_id))
    return res, obs


def empty_scans(scenario, seed: int, duration_s: float = 20.0) -> dict[str, list]:
    """The site with nobody in it (commissioning): what the background is learnt from by default."""
    empty = dataclasses.replace(scenario, arrivals_per_min=0.0, warmup_s=0.0)
    out: dict[str, list] = {s.id: [] for s in scenario.sensors}
    for fr in iter_simulation(empty, duration_s, seed + 100_000):
        out[fr.sensor].append(fr.scan)
    return out


def chain_for(result, params: Params | None = None, background_scans: dict[str, list] | None = None) -> Chain:
    """The in-process chain with the true calibration; backgrounds fitted on
    background_scans (default: the run's own scans, as calibrating on the same log)."""
    params = params or Params()
    stages = {}
    for s in result.sensors:
        src = background_scans or result.scans
        stack = np.stack([sc.ranges for sc in src[s.id]])
        bg = fit(stack, s.angle_min, s.angle_increment, range_max=s.range_max, unknown_fraction=0.95)
        det = make_detector("background", params.fusion_table, bg, s.range_max)
        stages[s.id] = SensorStage(s.id, det, SensorCal(s.x, s.y, s.yaw, s.time_offset_ms))
    portals = [(p.name, p.polygon) for p in result.portals]
    return Chain(stages, result.sensors[0].id, portals, params)


def evaluate(result, chain: Chain, threshold: float = 0.5, observable: set | None = None) -> dict[str, float]:
    truth = ev.frames_from_rows(result.truth_tracks)
    hyp = ev.frames_from_rows(chain.tracks)
    mot = ev.clear_mot(truth, hyp, threshold)
    mota_obs = float("nan")
    if observable is not None:
        for t, objs in truth.items():
            for o in objs:
                o.care = (t, o.id) in observable
        mot_o = ev.clear_mot(truth, hyp, threshold)
        mota_obs = mot_o.mota
    dets: dict[float, list[ev.Obj]] = {}
    for d in chain.detections:
        dets.setdefault(d.t_ms, []).append(ev.Obj(-1, d.x, d.y, "", d.score))
    det = ev.detection_ap(truth, dets, threshold)
    tev = [ev.EventRec(e.t_ms, e.track_id, e.event, e.x, e.y, e.portal) for e in result.truth_events]
    hev = [ev.EventRec(e.t_ns / 1_000_000, e.track_id, e.event, e.x, e.y, e.portal) for e in chain.events]
    es = ev.event_scores(tev, hev, time_tol_ms=EVENT_TOL_MS)
    return dict(
        mota_obs=mota_obs, mota=mot.mota, motp=mot.motp, idsw=mot.id_switches, fp=mot.false_positives, miss=mot.misses,
        gt=mot.gt, truth_ids=mot.truth_ids, hyp_ids=mot.hyp_ids, state_acc=mot.state_accuracy,
        enter_exit_f1=es.f1(("enter", "exit")), walk_stop_f1=es.f1(("walk", "stop")),
        ap=det.ap, det_recall=det.recall, det_precision=det.precision,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="hall")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--crowd", type=float, default=1.0, help="arrival rate factor")
    ap.add_argument("--threshold", type=float, default=0.5)
    ap.add_argument("--out", type=Path, help="write each seed's CSVs below this folder")
    ap.add_argument("--bg-from-log", action="store_true",
                    help="learn the backgrounds from the run's own scans (default: from 20 s of the empty site)")
    args = ap.parse_args(argv)
    print(f"{'seed':>4} {'MOTAobs':>7} {'MOTA':>6} {'MOTP':>5} {'IDsw':>4} {'FP':>5} {'miss':>5} {'GT':>6} {'ids t/h':>8} "
          f"{'ent/ex F1':>9} {'w/s F1':>6} {'state':>6} {'AP':>5} {'ms/frame':>8}")
    rows = []
    for seed in args.seeds:
        sc = presets.get(args.preset, crowd=args.crowd)
        result, observable = simulate_with_visibility(sc, args.duration, seed)
        chain = chain_for(result, background_scans=None if args.bg_from_log else empty_scans(sc, seed))
        t0 = time.perf_counter()
        run_scans(chain, result.scans)
        dt = time.perf_counter() - t0
        m = evaluate(result, chain, args.threshold, observable)
        m["ms_per_frame"] = 1e3 * dt / max(chain.frames, 1)
        rows.append(m)
        if args.out:
            chain.write_csvs(args.out / f"seed{seed}")
        print(f"{seed:>4} {m['mota_obs']:7.3f} {m['mota']:6.3f} {m['motp']:5.3f} {m['idsw']:4d} {m['fp']:5d} {m['miss']:5d} {m['gt']:6d} "
              f"{m['truth_ids']:>3}/{m['hyp_ids']:<4} {m['enter_exit_f1']:9.3f} {m['walk_stop_f1']:6.3f} "
              f"{m['state_acc']:6.3f} {m['ap']:5.3f} {m['ms_per_frame']:8.2f}", flush=True)
    if len(rows) > 1:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in ("mota_obs", "mota", "enter_exit_f1", "state_acc", "ap")}
        print(f"mean MOTA (observable) {mean['mota_obs']:.3f}  MOTA (all truth) {mean['mota']:.3f}  enter/exit F1 {mean['enter_exit_f1']:.3f}  "
              f"state accuracy {mean['state_acc']:.3f}  AP {mean['ap']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
