"""The follower's pure part (algorithms/follower.py): which person it follows, that it keeps
that person and no one else, and the commands it gives a robot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from peopleflow.algorithms.follower import Follower, FollowerParams, TrackView

DT_NS = 40_000_000  # 25 Hz frames
NONE = np.zeros((0, 2))
# the contract's window alone: no wait for tracks to settle, nor for evidence of a person
AT_ONCE = FollowerParams(pick_after_s=0.0, pick_track_s=0.0, pick_moved_m=0.0)


def run(f: Follower, frames, obstacles=NONE, start: int = 0):
    """Step through frames (lists of TrackView); the commands."""
    return [f.step(start + k * DT_NS, tracks, obstacles) for k, tracks in enumerate(frames)]


def at(id: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0, **kw) -> TrackView:
    return TrackView(id, x, y, vx, vy, **kw)


def test_first_target_is_the_nearest_person_ahead_within_the_contract_window():
    f = Follower(AT_ONCE)
    frame = [at(1, 0.3, 0.0),                       # too near
             at(2, 1.5 * math.cos(math.radians(45)), 1.5 * math.sin(math.radians(45))),  # off to the side
             at(3, 3.0, 0.5),                       # 9.5 deg, 3.04 m: the one
             at(4, 3.5, -0.2),                      # ahead but further
             at(5, -2.0, 0.0)]                      # behind
    c = f.step(0, frame, NONE)
    assert c.target_id == 3
    assert c.range_m == pytest.approx(math.hypot(3.0, 0.5))
    assert c.bearing_rad == pytest.approx(math.atan2(0.5, 3.0))


def test_no_one_in_the_window_means_no_target_and_zero_commands():
    f = Follower(AT_ONCE)
    cmds = run(f, [[at(1, 5.0, 0.0), at(2, 1.0, 1.5)]] * 10)
    assert all(c.target_id is None and math.isnan(c.range_m) for c in cmds)
    assert all(c.v_mps == 0.0 and c.w_radps == 0.0 for c in cmds)


def test_target_option_waits_for_that_track_and_ignores_nearer_people():
    f = Follower(target_id=7)
    cmds = run(f, [[at(1, 2.0, 0.0)]] * 5 + [[at(1, 2.0, 0.0), at(7, 3.0, 2.5)]] * 5)
    assert [c.target_id for c in cmds] == [None] * 5 + [7] * 5


def walk_past(steps: int, speed: float = 0.8):
    """Target 1 stands at 3 m ahead; person 2 walks across right past it (0.3 m in front)."""
    for k in range(steps):
        y = -2.0 + speed * k * DT_NS / 1e9
        yield [at(1, 3.0, 0.0), at(2, 2.7, y, 0.0, speed)]


def test_identity_kept_when_another_person_passes_close_and_the_target_track_ends():
    f = Follower(AT_ONCE)
    frames = list(walk_past(62))                            # person 2 reaches the target's place
    c = run(f, frames)
    assert {x.target_id for x in c} == {1}
    # the target's track ends right as person 2 stands where it was: person 2 is no candidate
    hidden = [[at(2, 2.7, 0.0 + 0.8 * k * DT_NS / 1e9, 0.0, 0.8)] for k in range(20)]
    c = run(f, hidden, start=62 * DT_NS)
    assert all(x.target_id in (1, None) for x in c), "never follows the passer-by"
    assert all(x.target_id != 2 for x in c)


def test_no_switch_to_a_nearer_person_when_the_target_track_ends():
    p = FollowerParams()
    f = Follower(p, target_id=1)
    run(f, [[at(1, 3.0, 0.2), at(2, 1.2, 0.0)]] * 10)
    n = int((p.lost_after_s + p.search_for_s + 1.0) * 1e9 / DT_NS)
    c = run(f, [[at(2, 1.2, 0.0)]] * n, start=10 * DT_NS)  # 1's track ends; 2 stays, nearer
    assert all(x.target_id in (1, None) for x in c)
    assert c[-1].target_id is None and c[-1].v_mps == 0.0 and c[-1].w_radps == 0.0, "dropped after the search"
    # a new track far from where the target was is someone else too
    c = run(f, [[at(2, 1.2, 0.0), at(9, 2.0, -2.0)]] * 10, start=(10 + n) * DT_NS)
    assert all(x.target_id is None for x in c)


def test_target_reacquired_on_a_new_track_where_it_is_predicted_and_only_when_unambiguous():
    f = Follower(target_id=1)
    walking = [[at(1, 3.0 + 0.5 * k * DT_NS / 1e9, 0.0, 0.5, 0.0), at(2, 2.0, 2.5)] for k in range(10)]
    run(f, walking)
    t = 10 * DT_NS
    x_pred = 3.0 + 0.5 * 0.6  # 0.6 s later, at its speed
    # hidden 0.6 s, then a new track 5 where the target should be, leg widths alike
    run(f, [[at(2, 2.0, 2.5)]] * 15, start=t)
    t += 15 * DT_NS
    c = f.step(t, [at(2, 2.0, 2.5), at(5, x_pred + 0.1, 0.05, 0.5, 0.0)], NONE)
    assert c.target_id == 5 and f.reacquired == 1
    # the same situation with a second new person about as close: no one
    f2 = Follower(target_id=1)
    run(f2, walking)
    run(f2, [[at(2, 2.0, 2.5)]] * 15, start=10 * DT_NS)
    c = f2.step(t, [at(2, 2.0, 2.5), at(5, x_pred + 0.1, 0.05, 0.5, 0.0), at(6, x_pred, -0.3, 0.5, 0.0)], NONE)
    assert c.target_id == 1 and c.state == "coast", "ambiguous: keep looking, follow neither"


def test_leg_widths_that_differ_rule_out_a_new_track():
    f = Follower(target_id=1)
    run(f, [[at(1, 3.0, 0.0, leg_widths=(0.12, 0.13))]] * 10)
    c = run(f, [[]] * 5 + [[at(4, 3.0, 0.0, leg_widths=(0.25, 0.26))]] * 5, start=10 * DT_NS)
    assert all(x.target_id in (1, None) for x in c)
    c = f.step(20 * DT_NS, [at(8, 3.0, 0.0, leg_widths=(0.125, 0.125))], NONE)
    assert c.target_id == 8


def test_commands_stay_within_speed_acceleration_and_turn_limits():
    # without other people as obstacles: the track jumping to 0.8 m ahead is someone else then, in
    # the path, and a person in the path stops the robot at once (the tests further down)
    p = FollowerParams(people_horizon_s=0.0)
    f = Follower(p, target_id=1)
    far = [[at(1, 3.9, 1.5)]] * 100                        # far and to the left: drive and turn
    near = [[at(1, 0.8, 0.0)]] * 100                       # too near: never back up (max_back_v = 0)
    cmds = run(f, far + near)
    v = np.array([c.v_mps for c in cmds])
    w = np.array([c.w_radps for c in cmds])
    dt = DT_NS / 1e9
    assert v.max() <= p.max_v + 1e-9 and v.min() >= -p.max_back_v - 1e-9
    assert np.abs(w).max() <= p.max_w + 1e-9
    assert np.abs(np.diff(v)).max() <= p.max_acc * dt + 1e-9
    assert np.abs(np.diff(w)).max() <= p.max_w_acc * dt + 1e-9
    assert v[99] > 0.3 and w[99] > 0.3, "it does drive after a target that is far and to its left"
    assert v[-1] == 0.0


def test_stops_for_an_obstacle_in_its_path_but_not_for_the_target_itself():
    p = FollowerParams()
    target = [[at(1, 4.0, 0.0)]] * 60
    legs = np.array([[4.0, 0.1], [4.0, -0.1], [3.9, 0.12], [4.05, -0.12]])  # the target's own points
    free = run(Follower(p, 1), target, legs)
    assert free[-1].v_mps > 0.5, "the target's own scan points are no obstacle"
    box = np.vstack([legs, [[0.5, 0.0], [0.5, 0.2]]])      # a box 0.5 m ahead, inside the corridor
    blocked = run(Follower(p, 1), target, box)
    assert all(c.v_mps == 0.0 for c in blocked)
    aside = np.vstack([legs, [[0.5, 0.8]]])                 # beside the path: no matter
    assert run(Follower(p, 1), target, aside)[-1].v_mps == pytest.approx(free[-1].v_mps)
    slowed = run(Follower(p, 1), target, np.vstack([legs, [[1.0, 0.0]]]))
    assert 0.0 < slowed[-1].v_mps < free[-1].v_mps
    # driving, then a box appears within the stop distance: it stops at once
    f = Follower(p, 1)
    run(f, target, legs)
    assert f.step(60 * DT_NS, target[0], box).v_mps == 0.0


def test_a_lost_target_stops_the_robot_which_turns_in_place_toward_it_then_gives_up():
    p = FollowerParams()
    f = Follower(p, target_id=1)
    run(f, [[at(1, -0.5, 3.0)]] * 2)                       # seen briefly far to the left (100 deg)
    n = int((p.lost_after_s + p.search_for_s + 0.5) * 1e9 / DT_NS)
    cmds = run(f, [[]] * n, start=2 * DT_NS)               # gone; the robot dead-reckons its own turns
    hidden = np.arange(1, n + 1) * DT_NS / 1e9
    held = [c for c, h in zip(cmds, hidden, strict=True) if h < p.lost_after_s + p.search_for_s]
    search = [c for c, h in zip(cmds, hidden, strict=True) if p.lost_after_s + 1.0 < h < p.lost_after_s + p.search_for_s]
    assert search and all(c.state == "search" and c.target_id == 1 and c.v_mps == 0.0 for c in search)
    # coasting, then searching, it turns toward the left, where it was (and no further)
    assert max(c.w_radps for c in held) > p.search_w / 2 and all(c.w_radps >= 0.0 for c in held)
    assert abs(search[-1].bearing_rad) <= p.bearing_tol_rad, "faces where it was last seen"
    assert cmds[-1].target_id is None and cmds[-1].v_mps == 0.0 and cmds[-1].w_radps == 0.0
    assert math.isnan(cmds[-1].range_m)


def test_first_pick_waits_for_a_person_and_never_takes_clutter_hopping_about():
    """A track on a row of chair legs (nearer, hopping 0.2 m between the legs) and the person,
    further, walking away: the person is the first target, the clutter never."""
    p = FollowerParams()
    frames = []
    for k in range(int(2.5e9 / DT_NS)):
        t = k * DT_NS / 1e9
        hop = 0.2 * (k % 3 == 1)
        frames.append([at(1, 2.0 + hop, 0.9), at(2, 2.5 + 0.8 * t, 0.0, 0.8, 0.0)])
    cmds = run(Follower(p), frames)
    held = [(k * DT_NS / 1e9, c.target_id) for k, c in enumerate(cmds) if c.target_id is not None]
    assert held and {i for _, i in held} == {2}
    assert held[0][0] >= p.pick_after_s, "the tracks settle first"
    # a person standing alone in front is picked too, once seen pick_standing_s
    cmds = run(Follower(p), [[at(3, 2.5, 0.1)]] * int((p.pick_standing_s + 0.5) * 1e9 / DT_NS))
    first = next(k for k, c in enumerate(cmds) if c.target_id == 3)
    assert first * DT_NS / 1e9 == pytest.approx(p.pick_standing_s, abs=0.05)


def test_a_track_jumping_onto_something_else_before_the_pick_is_no_walker():
    """Clutter whose id the tracker moves 0.8 m at once looks like a walker by its net
    displacement; the jump starts its history anew, so it stays clutter."""
    p = FollowerParams()
    frames = [[at(1, 2.0, 0.0)]] * 10 + [[at(1, 2.6, 0.5)]] * 40
    assert all(c.target_id is None for c in run(Follower(p), frames))


def test_points_on_the_robots_own_frame_are_no_obstacle():
    p = FollowerParams()
    target = [[at(1, 4.0, 0.0)]] * 60
    own = np.array([[0.08, 0.22], [0.08, -0.22], [0.1, 0.2]])  # its frame legs, in the corridor
    assert run(Follower(p, 1), target, own)[-1].v_mps > 0.5
    box = np.vstack([own, [[0.4, 0.0]]])                    # just beyond the footprint: an obstacle
    assert run(Follower(p, 1), target, box)[-1].v_mps == 0.0


def test_feed_forward_keeps_pace_with_a_walker_at_the_set_distance():
    """A target walking away at 0.8 m/s, kept at 2.5 m: the command settles at its speed
    (a proportional law alone would lag 0.8 / k_v behind to get it)."""
    p = FollowerParams()
    f = Follower(p, 1)
    cmds = run(f, [[at(1, p.distance_m, 0.0, 0.8, 0.0)]] * 75)
    assert cmds[-1].v_mps == pytest.approx(0.8, abs=0.02)
    still = run(Follower(p, 1), [[at(1, p.distance_m, 0.0)]] * 75)
    assert still[-1].v_mps == 0.0
    coming = run(Follower(p, 1), [[at(1, p.distance_m, 0.0, -0.8, 0.0)]] * 75)
    assert coming[-1].v_mps == 0.0, "a target walking toward the robot is no reason to back up or drive"


def test_with_a_people_horizon_it_stops_for_someone_about_to_cross_its_path():
    p = FollowerParams(people_horizon_s=1.0)
    target = [[at(1, 4.0, 0.0)]] * 60
    crossing = [[at(1, 4.0, 0.0), at(2, 0.7, -1.0, 0.0, 1.2)]] * 60  # not in the path yet, in 0.5-1 s
    assert run(Follower(p, 1), target)[-1].v_mps > 0.5
    assert run(Follower(p, 1), crossing)[-1].v_mps < 0.1, "slows down to a crawl before it"
    assert run(Follower(FollowerParams(people_horizon_s=0.0), 1), crossing)[-1].v_mps > 0.5, "0: off"
    assert FollowerParams().people_horizon_s > 0, "on by default"


FIXED = (0.0, 0.0, 0.0)  # the sensor's pose given: a robot that stands (tracks in its frame are world)


def walk(k: int, x0: float = 2.5, v: float = 0.8) -> float:
    return x0 + v * k * DT_NS / 1e9


def test_a_track_that_slides_onto_someone_next_to_the_target_is_refused():
    """The tracker's id slides from the target onto a person standing beside it (their legs mix)
    while the target walks on, seen by the detector only (no track yet): while someone is that
    near, the follower coasts on its prediction; when they part, someone (the target's own
    detection) is nearer where the target should be than the track, so the track's id is no
    longer the target, and the robot is never steered at the standing person."""
    f = Follower(FollowerParams(pick_after_s=0.0, pick_track_s=0.0, pick_moved_m=0.0, part_s=0.5))
    standing = (3.6, 0.45)  # a person standing 0.45 m from the target's path

    def people(k: int) -> np.ndarray:
        return np.array([[*standing, 0.6], [walk(k), 0.0, 0.6]])

    cmds = [f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.zeros((0, 3))) for k in range(25)]
    assert all(c.target_id == 1 and c.state == "follow" for c in cmds[1:])
    x = walk(25)
    for k in range(25, 75):
        tx = min(x + 0.8 * (k - 25) * DT_NS / 1e9, 3.6)
        ty = 0.45 * (tx - x) / (3.6 - x)
        c = f.step(k * DT_NS, [at(1, tx, ty, 0.8 if tx < 3.6 else 0.0, 0.0)], NONE, FIXED, people=people(k))
        assert c.state != "follow" or math.hypot(c.range_m * math.cos(c.bearing_rad) - tx,
                                                 c.range_m * math.sin(c.bearing_rad) - ty) > 0.3, \
            "never steered at the track while someone else is next to it, nor once it slid"
    assert f.target is not None and f.target.gone_id


def test_a_person_passing_the_target_leaves_it_followed_after_they_part():
    f = Follower(AT_ONCE)
    for k in range(25):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.zeros((0, 3)))
    for k in range(25, 40):  # someone passes 0.5 m beside the target (within contest_m) for 0.6 s
        c = f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.array([[walk(k), 0.5, 0.8]]))
        assert c.state == "coast"
    parted = [f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.zeros((0, 3)))
              for k in range(40, 60)]  # parted for 0.8 s: followed again after part_s
    assert parted[-1].state == "follow" and parted[-1].target_id == 1 and not f.target.gone_id


def test_a_track_missing_from_a_frame_or_two_is_still_the_target():
    """The detector misses the target's legs in two frames: the tracker reports no track there
    but keeps the id. The follower coasts, then follows the same id: no re-acquisition, no lapse."""
    f = Follower(target_id=1)
    frames = ([[at(1, walk(k), 0.0, 0.8)] for k in range(10)] + [[], []]
              + [[at(1, walk(k), 0.0, 0.8)] for k in range(12, 20)])
    c = [f.step(k * DT_NS, tracks, NONE, FIXED) for k, tracks in enumerate(frames)]
    assert [x.state for x in c[10:12]] == ["coast", "coast"]
    assert all(x.state == "follow" and x.target_id == 1 for x in c[12:])
    assert f.reacquired == 0 and not f.target.gone_id


def test_a_hidden_walker_is_looked_for_where_its_path_goes_not_where_its_gait_swung():
    """A leg track's velocity swings with the gait: here 1.6 and 0 m/s in turn for a walker at
    0.8 m/s, 1.6 in its last frame. Hidden for 1.5 s, the target is looked for where its path
    says (at 0.8 m/s), and the new track there is taken; at 1.6 m/s it would be 1.2 m further."""
    f = Follower(target_id=1)
    for k in range(25):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 1.6 if k % 2 == 0 else 0.0)], NONE, FIXED)
    hidden = int(1.5e9 / DT_NS)
    for k in range(25, 25 + hidden):
        f.step(k * DT_NS, [], NONE, FIXED)
    k = 25 + hidden
    c = f.step(k * DT_NS, [at(5, walk(k), 0.05, 0.8)], NONE, FIXED)
    assert c.target_id == 5 and c.state == "follow" and f.reacquired == 1
    assert math.hypot(f.target.vx - 0.8, f.target.vy) < 0.1


def looks(bw: float, bh: float, fw: float, fh: float) -> dict[str, float]:
    return {"body_w": bw, "body_h": bh, "face_w": fw, "face_h": fh}


TARGET_LOOKS = looks(0.45, 0.62, 0.15, 0.21)
OTHER_LOOKS = looks(0.52, 0.55, 0.17, 0.24)  # about 2 spreads among adults off on each


def walked_with_looks(f: Follower, frames: int = 25) -> None:
    for k in range(frames):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8, features=TARGET_LOOKS)], NONE, FIXED)


def test_a_new_track_that_looks_like_someone_else_is_not_the_target():
    """Appearance (the camera's body and face sizes, learned while the target is followed)
    rules out a new track where the target should be that does not look like it."""
    f = Follower(target_id=1)
    walked_with_looks(f)
    k = 25 + 10  # hidden 0.4 s
    for j in range(25, k):
        f.step(j * DT_NS, [], NONE, FIXED)
    c = f.step(k * DT_NS, [at(5, walk(k), 0.0, 0.8, features=OTHER_LOOKS)], NONE, FIXED)
    assert c.target_id == 1 and c.state == "coast" and f.reacquired == 0
    c = f.step((k + 1) * DT_NS, [at(6, walk(k + 1), 0.0, 0.8, features=TARGET_LOOKS)], NONE, FIXED)
    assert c.target_id == 6 and c.state == "follow", "the one that looks like it is"


def test_beside_someone_as_near_only_a_target_that_looks_like_itself_is_taken_back():
    """Two new tracks about as near the prediction: without appearance no one is taken (who is
    who is unclear); when one looks like the target and the other does not, the target is."""
    def hidden_then(f: Follower, tracks: list[TrackView]):
        for j in range(25, 35):
            f.step(j * DT_NS, [], NONE, FIXED)
        return f.step(35 * DT_NS, tracks, NONE, FIXED)

    x = walk(35)
    f = Follower(target_id=1)
    walked_with_looks(f)
    c = hidden_then(f, [at(5, x, 0.05, 0.8), at(6, x, -0.35, 0.8)])
    assert c.target_id == 1 and c.state == "coast", "no appearance: ambiguous, no one"
    f = Follower(target_id=1)
    walked_with_looks(f)
    c = hidden_then(f, [at(5, x, 0.05, 0.8, features=OTHER_LOOKS), at(6, x, -0.35, 0.8, features=TARGET_LOOKS)])
    assert c.target_id == 6 and c.state == "follow"


def test_tracks_get_the_leg_widths_of_their_own_detection():
    """The frame's person detections carry their legs' widths (person_rows): the target learns
    those of the detection it is on, not those of one 0.5 m off (someone else's)."""
    from peopleflow.algorithms.follower import person_rows

    people = person_rows(np.array([[2.05, 0.02], [3.5, 1.0]]), np.array([0.9, 0.9]), [(0.12, 0.14), (0.2,)])
    assert people.shape == (2, 5) and math.isnan(people[1, 4])
    f = Follower(target_id=1)
    f.step(0, [at(1, 2.0, 0.0), at(2, 3.0, 1.0)], NONE, FIXED, people=people)
    assert f.target.model.mean[4:].tolist() == pytest.approx([0.12, 0.14])
    f = Follower(target_id=2)
    f.step(0, [at(1, 2.0, 0.0), at(2, 3.0, 1.0)], NONE, FIXED, people=people)
    assert f.target.model.count[4:].tolist() == [0, 0]


def test_the_follower_stage_learns_the_targets_leg_widths_from_the_detections():
    """On the bus: a detections message's leg_widths reach the follower's target."""
    from message_examples import examples
    from peopleflow import messages
    from peopleflow.stages import FollowerStage, decode_follow_tracks, decode_obstacles

    ex = examples()
    stage = FollowerStage(AT_ONCE, "sick", (0.0, 0.0, 0.0), target_id=7)
    stage.on_detections(decode_obstacles(messages.encode(ex["detections"])))
    (frame,) = stage.on_tracks(decode_follow_tracks(messages.encode(ex["tracks"])))
    assert stage.follower.target is not None and stage.follower.target.id == 7
    assert stage.follower.target.model.mean[4:].tolist() == pytest.approx([0.12, 0.14])


def test_laser_and_camera_positions_are_fused_by_their_errors():
    """Stereo's range error grows with the square of the range, its bearing error is small:
    near (1 m: stereo to about a centimetre), the camera's position counts more than the
    laser's; far, the laser decides the range while the camera still pulls across the line
    of sight."""
    from peopleflow.algorithms.follower import fuse_laser_vision

    p = FollowerParams()
    near = fuse_laser_vision((1.0, 0.0), (1.1, 0.0), p)
    assert 1.06 < near[0] < 1.1, "near: mostly the camera's"
    far = fuse_laser_vision((6.0, 0.0), (6.6, 0.1), p)
    assert abs(far[0] - 6.0) < 0.02, "far: the laser's range"
    assert 0.02 < far[1] < 0.09, "the camera's bearing still counts across the line of sight"
    # the follower steers by the fused position
    f = Follower(target_id=1)
    c = f.step(0, [at(1, 1.0, 0.0, vision_xy=(1.1, 0.0))], NONE, FIXED)
    assert c.range_m == pytest.approx(math.hypot(*fuse_laser_vision((1.0, 0.0), (1.1, 0.0), p)))


def test_a_target_without_a_track_is_held_by_its_own_detection_and_not_by_someone_elses():
    """The tracker has no track on the target for a while (its legs score too low to start one)
    but the detections still mark it: the follower keeps following it there under its id; a
    candidate with another person about as near is no proof, and the target is coasted."""
    f = Follower(target_id=1)
    for k in range(25):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.zeros((0, 3)))
    for k in range(25, 75):  # 2 s without a track, its detection walking on
        c = f.step(k * DT_NS, [], NONE, FIXED, people=np.array([[walk(k), 0.02, 0.3]]))
        assert c.state == "follow" and c.target_id == 1
        assert c.range_m == pytest.approx(math.hypot(walk(k), 0.02))
    k = 75
    two = np.array([[walk(k), 0.02, 0.3], [walk(k) + 0.3, -0.5, 0.3]])
    c = f.step(k * DT_NS, [], NONE, FIXED, people=two)
    assert c.state == "coast"


def test_an_id_seen_beside_the_target_that_jumps_onto_it_may_be_the_target():
    """The tracker hands ids about when people hide each other: id 2, on someone 2 m off,
    jumps onto the target when the target's own track ends. An id that jumped is no longer
    'someone seen beside the target', so the target is taken back on it."""
    f = Follower(target_id=1)
    for k in range(25):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8), at(2, 2.0, 2.0)], NONE, FIXED)
    for k in range(25, 30):  # hidden a moment, 2 still off to the side
        f.step(k * DT_NS, [at(2, 2.0, 2.0)], NONE, FIXED)
    c = f.step(30 * DT_NS, [at(2, walk(30), 0.0, 0.8)], NONE, FIXED)
    assert c.target_id == 2 and c.state == "follow" and f.reacquired == 1


def test_after_a_passer_by_the_target_is_the_nearest_of_the_two_even_where_the_prediction_drifted():
    """The target stops while someone passes right beside it: its prediction walks on at its
    old speed. When they part, the target's track is much nearer that prediction than the
    passer-by: it is the target, though further than the verify gate from where it should be."""
    f = Follower(AT_ONCE)
    for k in range(25):
        f.step(k * DT_NS, [at(1, walk(k), 0.0, 0.8)], NONE, FIXED, people=np.zeros((0, 3)))
    x = walk(25)  # it stops here
    for k in range(25, 40):  # the passer-by beside it, 0.5 m off, for 0.6 s
        c = f.step(k * DT_NS, [at(1, x, 0.0), at(3, x + 0.2, 0.5, 0.0, 0.8)], NONE, FIXED)
        assert c.state == "coast"
    parted = f.step(40 * DT_NS, [at(1, x, 0.0), at(3, x + 0.2, 1.2, 0.0, 0.8)], NONE, FIXED)
    assert parted.state == "follow" and parted.target_id == 1


def test_no_first_pick_of_a_person_with_someone_right_beside_them():
    f = Follower(AT_ONCE)
    beside = np.array([[3.0, 0.4, 0.6]])  # an untracked person candidate 0.4 m from track 1
    c = f.step(0, [at(1, 3.0, 0.0)], NONE, FIXED, people=beside)
    assert c.target_id is None
    c = f.step(DT_NS, [at(1, 3.0, 0.0)], NONE, FIXED, people=np.array([[3.0, 1.5, 0.6]]))
    assert c.target_id == 1


def meet(f: Follower, swap: bool) -> list:
    """Target 1 walks east at 0.8 m/s past person 2, who stands 0.3 m off its path (they contest).
    While they are close the tracker keeps the ids to their people, or slides each onto the
    other; when they part, the tracks go on as the people do: the walker walks on, the other
    stands."""
    stand = (4.0, 0.3)

    def tracks(k: int, slide: float) -> list[TrackView]:
        wx, sx, sy = walk(k), *stand
        one = at(1, wx + slide * (sx - wx), slide * sy, 0.8 * (1 - slide))
        two = at(2, sx + slide * (wx - sx), sy - slide * sy, 0.8 * slide)
        return [one, two]

    return [f.step(k * DT_NS, tracks(k, 0.0 if not swap or k < 40 else min(1.0, (k - 40) / 20)), NONE, FIXED)
            for k in range(100)]


def test_after_meeting_someone_with_a_track_who_moves_on_as_who_moved_tells_them_apart():
    for swap, target_id in ((False, 1), (True, 2)):
        f = Follower(target_id=1)
        cmds = meet(f, swap)
        assert any(c.state == "coast" for c in cmds[40:60]), "they contest as the target passes"
        last = cmds[-1]
        assert last.state == "follow" and last.target_id == target_id, swap
        assert last.range_m == pytest.approx(walk(99), abs=0.05), "on the walker, never the one who stood"
