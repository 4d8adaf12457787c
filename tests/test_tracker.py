"""Tracker on constructed cases: crossing people, occlusion and reappearance, walk/stop
hysteresis, confirmation and deletion, visibility-aware coasting."""

from __future__ import annotations

import math

import numpy as np

from peopleflow.algorithms.people import Person
from peopleflow.algorithms.tracker import Tracker, TrackerParams

DT_NS = 40_000_000  # 25 Hz
T0 = 1_375_192_800_000_000_000


def person(x: float, y: float, legs: bool = True) -> Person:
    lg = [(x, y + 0.12), (x, y - 0.12)] if legs else [(x, y)]
    return Person(x, y, 1.0, lg)


def run(tracker: Tracker, frames: list[list[Person]], visible=None):
    out = []
    for k, people in enumerate(frames):
        out.append(tracker.step(T0 + k * DT_NS, people, visible))
    return out


def test_crossing_people_keep_their_ids():
    frames = []
    for k in range(150):  # 6 s, crossing at 3 s
        t = k * 0.04
        frames.append([person(-3 + 1.0 * t, -3 + 1.0 * t), person(-3 + 1.0 * t, 3 - 1.0 * t)])
    res = run(Tracker(), frames)
    ids_first = {round(tr.y) for tr in res[20][0]}  # both confirmed
    assert len(res[20][0]) == 2 and len(ids_first) == 2
    # who is below at the start is above at the end (they crossed), ids unchanged
    start = {tr.id: tr.y for tr in res[20][0]}
    end = {tr.id: tr.y for tr in res[-1][0]}
    assert set(start) == set(end)
    for tid in start:
        assert math.copysign(1, start[tid]) != math.copysign(1, end[tid])


def test_occlusion_then_reappearance_keeps_the_id():
    frames = []
    for k in range(150):
        t = k * 0.04
        x = -3 + 1.2 * t
        hidden = 2.0 <= t < 3.2  # 1.2 s behind someone else
        frames.append([] if hidden else [person(x, 0.0)])
    res = run(Tracker(), frames)
    before = {tr.id for tr in res[45][0]}
    after = {tr.id for tr in res[-1][0]}
    assert len(before) == 1 and before == after
    # while hidden it coasts (reported for a short while, predicted forward), never ended
    assert all(not ended for _, ended in res)
    coasting = [tr for tr in res[52][0]]
    assert all(tr.coasting for tr in coasting)


def test_gone_in_plain_view_is_not_reported_and_ends():
    frames = [[person(1.0 + 0.04 * k, 0.0)] for k in range(30)] + [[] for _ in range(40)]
    res = run(Tracker(), frames, visible=lambda xy: np.ones(len(xy), dtype=bool))
    assert len(res[29][0]) == 1
    assert len(res[36][0]) == 0  # not reported once the sensors see through its place
    assert any(len(ended) == 1 for _, ended in res[30:])  # deleted soon after


def test_walk_stop_hysteresis():
    p = TrackerParams()
    rng = np.random.default_rng(0)
    frames, x = [], 0.0
    for k in range(400):
        t = k * 0.04
        if t < 4:
            v = 1.2
        elif t < 10:
            v = 0.0
        else:
            v = 1.2
        x += v * 0.04
        jitter = rng.normal(0, 0.03)  # a standing person's detections sway
        frames.append([person(x + jitter, 0.0)])
    res = run(Tracker(p), frames)
    states = [r[0][0].state if r[0] else None for r in res]
    changes = [(k, s) for k, s in enumerate(states) if s is not None and (k == 0 or states[k - 1] != s)]
    # one walk, one stop, one walk: noise never flips the state
    assert [s for _, s in changes] == ["walk", "stop", "walk"]
    k_stop = next(k for k, s in changes if s == "stop")
    k_walk = next(k for k, s in changes[1:] if s == "walk")
    assert 100 <= k_stop <= 100 + 30  # within 1.2 s of stopping
    assert 250 <= k_walk <= 250 + 25  # within 1 s of walking again


def test_confirmation_and_noise():
    # a one-frame blip never becomes a track; a person is confirmed after a few frames
    frames = [[person(5.0, 5.0)]] + [[] for _ in range(10)] + [[person(0.0, 0.0)] for _ in range(10)]
    res = run(Tracker(), frames)
    assert all(len(r[0]) == 0 for r in res[:11])
    assert len(res[-1][0]) == 1


def test_heading_follows_motion_and_legs():
    frames = [[person(0.0, 0.04 * k * 1.0)] for k in range(60)]  # walking along +y
    res = run(Tracker(), frames)
    tr = res[-1][0][0]
    assert abs(tr.heading - math.pi / 2) < 0.2
    assert tr.state == "walk"


def test_assignment_is_optimal_when_gated_pairs_compete():
    """Stage 1 takes gated pairs at once only when none share a track or a detection; when
    they do, the Hungarian assignment decides: here the nearest pair for B (0.45 m) would
    leave A without its only detection, the optimum matches both."""
    tr = Tracker(TrackerParams(gate_m=0.7))
    run(tr, [[person(0.0, 0.0), person(1.0, 0.0)] for _ in range(6)])  # two still people
    a, b = np.argsort(tr.positions()[:, 0]).tolist()  # the tracks' rows, A then B
    dets = [Person(0.55, 0.0, 1.0, []), Person(1.6, 0.0, 1.0, [])]
    assert sorted(tr._assign([a, b], dets, [0.7, 0.7])) == sorted([(a, 0), (b, 1)])
    # apart, each track has its own detection: the same pairs without the solver
    far = [Person(0.1, 0.0, 1.0, []), Person(1.1, 0.0, 1.0, [])]
    assert sorted(tr._assign([a, b], far, [0.7, 0.7])) == sorted([(a, 0), (b, 1)])
    # a detection outside every gate is nobody's
    assert tr._assign([a, b], [Person(5.0, 5.0, 1.0, [])], [0.7, 0.7]) == []


def test_a_crowd_beyond_the_first_allocation_keeps_its_ids():
    """40 people walking in columns (the state starts with room for 16 tracks and grows),
    the first row of them leaving after 2 s (rows are deleted and the rest move up)."""
    def crowd(k: int) -> list[Person]:
        t = k * 0.04
        out = []
        for i in range(40):
            col, row = i % 8, i // 8
            if row == 0 and t >= 2.0:
                continue  # the first row has left
            out.append(person(2.0 * col, 2.0 * row + 0.8 * t))
        return out

    res = run(Tracker(), [crowd(k) for k in range(150)])
    at_1s = {round(tr.x / 2.0) * 100 + round((tr.y - 0.8) / 2.0): tr.id for tr in res[25][0]}
    assert len(res[25][0]) == 40 and sorted(at_1s.values()) == list(range(1, 41))  # nobody was born twice
    ended = [tr.id for _, e in res for tr in e]
    assert sorted(ended) == sorted(at_1s[c * 100] for c in range(8))  # exactly the first row ended
    last = res[-1][0]
    assert len(last) == 32
    for tr in last:  # everyone else kept the id of their place
        assert at_1s[round(tr.x / 2.0) * 100 + round((tr.y - 0.8 * 149 * 0.04) / 2.0)] == tr.id
        assert tr.state == "walk" and abs(tr.vy - 0.8) < 0.1


def test_speed_window_at_a_high_frame_rate():
    """At 200 frames/s the speed window (0.8 s) would hold 160 detections, more than its ring
    keeps: the oldest go first, and the speed and state still follow the person."""
    dt_ns = 5_000_000
    tracker = Tracker()
    out = []
    for k in range(600):  # walking at 1 m/s for 1.5 s, then standing
        out.append(tracker.step(T0 + k * dt_ns, [person(min(k * 0.005, 1.5), 0.0)]))
    walking = out[250][0][0]
    assert walking.state == "walk" and abs(walking.vx - 1.0) < 0.15
    assert out[-1][0][0].state == "stop" and out[-1][0][0].id == walking.id


def test_parameters_reach_the_compiled_steps():
    """Confirmation and deletion follow the parameters given, not the defaults."""
    frames = [[person(0.0, 0.0)] for _ in range(20)] + [[] for _ in range(80)]  # 3.2 s unseen

    def first_report_and_end(params: TrackerParams) -> tuple[int, int]:
        res = run(Tracker(params), frames)
        return (next(k for k, (out, _) in enumerate(res) if out),
                next(k for k, (_, ended) in enumerate(res) if ended))

    default = first_report_and_end(TrackerParams())
    late, early = first_report_and_end(TrackerParams(confirm_hits=8, delete_unseen_s=0.5))
    assert default[0] < late == 7  # 8 hits: reported from the 8th frame (index 7)
    assert early < default[1] and early - 19 <= 0.5 / 0.04 + 1  # ended within 0.5 s unseen
