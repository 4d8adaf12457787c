"""The whole chain in one process (no bus) on a simulated hall with ground truth, and on
a real recording without labels.

Simulated: the crossroads hall with two sensors (SICK 25 Hz, Hokuyo 10 Hz, clock offset),
people entering and leaving through seven portals, groups walking abreast, people
standing at the vending machines, occlusions. Scored as tools/eval_sim.py does (truth
people out of every sensor's view are "don't care"; enter/exit matched within 3 s).

Real: leg_tracker's demo_stationary_simple_environment.bag: a fixed Hokuyo (512 beams,
10 Hz, 126 s); looking at the scans, three people walk loops in front of it for the
whole recording (tools/eval_bag.py --png draws it).
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"
sys.path.insert(0, str(TOOLS))

from eval_bag import summary, track_bag  # noqa: E402
from eval_sim import chain_for, empty_scans, evaluate, simulate_with_visibility  # noqa: E402
from peopleflow.chain import run_scans  # noqa: E402
from peopleflow.sim import presets  # noqa: E402

# The targets: MOTA >= 0.9 at 0.5 m, enter/exit F1 >= 0.9, walk/stop accuracy >= 0.95.
# The short run has only ~20 enter/exit events, so its F1 moves in steps of ~0.05: it is held
# to 0.8 here and to the target over several long seeds in the slow test below.
MOTA_MIN, STATE_ACC_MIN = 0.90, 0.95
SHORT_RUN_ENTER_EXIT_F1_MIN, ENTER_EXIT_F1_MIN = 0.80, 0.90


@pytest.fixture(scope="module")
def hall_run():
    sc = presets.get("hall")
    result, observable = simulate_with_visibility(sc, 90.0, seed=5)
    chain = chain_for(result, background_scans=empty_scans(sc, 5))
    run_scans(chain, result.scans)
    return result, chain, evaluate(result, chain, 0.5, observable)


def test_sim_hall_tracking_figures(hall_run):
    _, chain, m = hall_run
    assert m["mota_obs"] >= MOTA_MIN, m
    assert m["enter_exit_f1"] >= SHORT_RUN_ENTER_EXIT_F1_MIN, m
    assert m["state_acc"] >= STATE_ACC_MIN, m
    assert m["motp"] < 0.15, m
    assert m["hyp_ids"] <= 2 * m["truth_ids"], m  # ID churn stays bounded


def test_sim_hall_outputs_follow_the_contract(hall_run):
    result, chain, _ = hall_run
    ref_stamps = {s.stamp_ns for s in result.scans[result.sensors[0].id]}
    # one fused frame per reference scan, at that scan's stamp (milliseconds, as tracks.csv)
    assert chain.frames == len(ref_stamps)
    assert {round(r.t_ms, 3) for r in chain.tracks} <= {round(t / 1_000_000, 3) for t in ref_stamps}
    per_frame = Counter((r.t_ms, r.track_id) for r in chain.tracks)
    assert max(per_frame.values()) == 1  # one row per track per frame
    assert {r.state for r in chain.tracks} <= {"walk", "stop"}
    # enter / exit at most once per track; every track's first state is an event
    kinds = Counter((e.track_id, e.event) for e in chain.events if e.event in ("enter", "exit"))
    assert max(kinds.values()) == 1
    first_state = {}
    for r in chain.tracks:
        first_state.setdefault(r.track_id, r.state)
    state_events = {}
    for e in sorted(chain.events, key=lambda e: e.t_ns):
        if e.event in ("walk", "stop"):
            state_events.setdefault(e.track_id, e.event)
    assert state_events == first_state
    assert all(e.portal for e in chain.events if e.event in ("enter", "exit"))


@pytest.mark.slow
def test_sim_hall_targets_over_several_seeds():
    rows = []
    for seed in (1, 2, 3, 4):
        sc = presets.get("hall")
        result, observable = simulate_with_visibility(sc, 180.0, seed)
        chain = chain_for(result, background_scans=empty_scans(sc, seed))
        run_scans(chain, result.scans)
        rows.append(evaluate(result, chain, 0.5, observable))
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in ("mota_obs", "enter_exit_f1", "state_acc")}
    assert mean["mota_obs"] >= MOTA_MIN, rows
    assert mean["enter_exit_f1"] >= ENTER_EXIT_F1_MIN, rows
    assert mean["state_acc"] >= STATE_ACC_MIN, rows
    assert min(r["mota_obs"] for r in rows) >= MOTA_MIN - 0.03, rows


@pytest.mark.realdata
def test_real_bag_three_people_walking(shared_data):
    bag = shared_data / "leg_tracker" / "demo_stationary_simple_environment.bag"
    if not bag.exists():
        pytest.skip(f"{bag} not present")
    chain, scans = track_bag(bag)
    s = summary(chain)
    per_frame = Counter(r.t_ms for r in chain.tracks)
    three = sum(1 for n in per_frame.values() if n == 3)
    assert chain.frames == len(scans) == 1265
    assert three >= 0.7 * len(scans), (three, s)  # three people most of the time
    assert max(per_frame.values()) <= 4
    assert s["tracks"] <= 8, s  # little ID churn over 126 s
    assert s["max_duration_s"] >= 60 and s["median_duration_s"] >= 20, s
