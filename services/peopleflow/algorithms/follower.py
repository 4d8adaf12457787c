"""Person following: pick a target, keep its identity, and steer a robot after it.

Pure: tracks and obstacle points of one frame in, one velocity command out. Everything
is in the SENSOR frame of the robot's reference laser (x forward, y left) at the frame
time; track velocities are the person's own (ground) velocity expressed in the sensor's
axes. The follower remembers its target in a world frame: the sensor's pose given with
each step (`pose=`: the odometry frame of a mobile sensor, the site frame of a fixed
one), else the pose it dead-reckons from its own commands (a closed loop that executes
them). So "where the target was last seen" stays right while the robot turns to look.

Identity. The target is followed by its track id; a track missing from a frame or two (the
detector missed the legs) is coasted on, not given up, until lost_after_s. The target's
velocity for predictions is the slope of its own path over the last second, not the track's
latest estimate, which swings with the gait. When its track ends, or jumps (the
tracker moved its id onto someone else), the follower does not take the nearest person:
it re-acquires only a track it has not seen beside the target (an id that jumped since is
on someone new, perhaps the target), that appears where the target is predicted to be (a
gate that grows slowly with the time hidden), moving as it moved, with the same leg widths /
features when these are given, and only when no other person is nearly as close to the
prediction. Without a track of its own the target is held by its own detection, the one
person candidate near the prediction with no one else near (the tracker is slow to start a
track on legs that score low). Where the target should be: between where it was last seen
and where its walk takes it (it walks on or it stops; one that stood may have set off).
After someone passed close, who moves on as who moved decides when both had tracks; else its
track is the target again if it is where the target should be with no one nearer, or clearly
the nearest to that of everyone there (a track that fails is a suspect, not someone else).
Otherwise it holds no one: no target is better than a wrong one.

First target: --target ID from the frame it appears in; else the contract's rule (nearest
within +-30 deg ahead, 0.5-4 m) among the tracks that are people by their motion: a track
that walked steadily away from where it was first seen or has been there for 3 s (clutter
that the tracker takes for legs hops about in place), and with no one right beside it.

Obstacles: every scan point in the robot's corridor ahead, except the target's own and those
on the robot itself (nearer than the footprint's front: its frame legs); the speed law adds
the target's ground speed away from the robot as feed-forward (no lag behind a walker).

States of a held target: `follow` (its track is in the frame), `coast` (unseen for less
than lost_after_s: steer at its predicted position), `search` (lost: stop and turn in
place toward where it was last seen, for at most search_for_s; then it is dropped).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..vision.features import Match, TargetModel, feature_vector


@dataclass(frozen=True)
class FollowerParams:
    distance_m: float = 2.5  # keep the target at this range ...
    tolerance_m: float = 0.2  # ... give or take this much
    bearing_tol_rad: float = math.radians(10)  # ... and within this bearing
    max_v: float = 1.2  # m/s forward (a walker at 1 m/s must be caught up with)
    max_back_v: float = 0.0  # m/s backward (0: never backs up)
    max_acc: float = 0.9  # m/s^2 (a target that stops is 0.8 m nearer before a robot at 1 m/s stops at 0.6)
    max_w: float = 1.2  # rad/s
    max_w_acc: float = 2.0  # rad/s^2
    stop_distance_m: float = 0.6  # an obstacle in the path nearer than this: stop
    slow_distance_m: float = 1.5  # ... nearer than this: slow down
    robot_half_width_m: float = 0.45  # the path corridor's half width: the 0.35 m body plus room for a standing person's legs
    # other people count as obstacles where they are and where they walk to within this (0: off;
    # 1 s over 20 seeds of tools/follow_sim.py: 13 instead of 18 collisions with people, but 17
    # instead of 14 runs with a wrong-target frame: off until the tracks' ids hold better)
    people_horizon_s: float = 1.0
    # the robot's own footprint ahead of the sensor: points in the corridor nearer than this
    # are on the robot itself (frame legs, footrests; the body reaches 0.1 m ahead of a laser
    # mounted 0.25 m ahead of the centre of a 0.35 m radius base), never an obstacle
    footprint_front_m: float = 0.15
    lost_after_s: float = 2.0  # unseen this long: the target is lost (people passing in between hide it ~1-2 s)
    search_w: float = 0.4  # rad/s: turning in place toward where it was last seen ...
    search_for_s: float = 10.0  # ... for at most this long, then the target is dropped
    # first target (interfaces.md section 4): the nearest person within these
    pick_bearing_rad: float = math.radians(30)
    pick_min_m: float = 0.5
    pick_max_m: float = 4.0
    # ... that is a person: a track on clutter the tracker takes for legs (a row of chair legs)
    # hops about the legs while a person soon walks away steadily, and the tracker needs a few
    # frames to confirm the people in front. So no first pick in the first pick_after_s of the
    # run, and only of a track seen for pick_track_s that has moved pick_moved_m from where
    # it was first seen, in a steady direction (net displacement >= pick_steady times the
    # path), or that has been seen pick_standing_s (a person standing in front of the robot
    # is picked too, later). --target ID: at once. Every labelled scan before the pick is one
    # off the person (the held-out bar is 99 %): over 10 recordings of tools/
    # eval_follow_recording.py with no crowd, 1.0 s, 0.5 s and 0.3 m gave 0.977 of the scans
    # on the person, these 0.988 (the people bags of tools/eval_follow_bags.py: 0.462 against
    # 0.448, no more switches)
    pick_after_s: float = 0.0
    pick_track_s: float = 0.2
    pick_moved_m: float = 0.15
    pick_steady: float = 0.5
    pick_standing_s: float = 3.0
    # a track that moved further between two frames than max_person_speed_mps plus this (noise)
    # hopped: the tracker moved its id onto something else
    pick_jump_m: float = 0.3
    repick: bool = False  # after a target is dropped, pick a new one by the same rule (off: one target per run)
    # control law
    k_v: float = 1.0  # 1/s: speed per metre of range error
    k_w: float = 1.5  # 1/s: turn rate per radian of bearing
    feed_forward: float = 1.0  # times the target's speed away from the robot, added to v (no lag behind a walker)
    target_clearance_m: float = 0.4  # scan points this near the target are the target, not obstacles
    max_dt_s: float = 0.5  # a longer gap between frames counts as this long (limits)
    # identity
    predict_for_s: float = 2.0  # a hidden target is extrapolated at its speed this long at most
    velocity_window_s: float = 1.0  # ... its velocity: the slope of its path over this long ...
    velocity_min_span_s: float = 0.3  # ... once the path spans this (before: the track's own)
    max_person_speed_mps: float = 2.0  # ... and never faster than this
    # a target slower than this stands: unseen, it may have set off at start_mps, up to start_max_m
    standing_mps: float = 0.3
    start_mps: float = 0.6
    start_max_m: float = 1.0
    start_max_mps: float = 1.0  # ... and be walking at up to this
    reacquire_gate_m: float = 0.5  # a new track this near the prediction may be the target ...
    reacquire_growth_mps: float = 0.5  # ... the gate growing this much per second hidden ...
    # ... up to this. With the target's velocity from its path (velocity_window_s) predictions
    # land where it is, and a wide gate then takes others: over 40 seeds of tools/follow_sim.py
    # 0.8 m and ambiguity_m 1.0 give 8 runs with a wrong-target frame and 1 collision with a
    # person (0.432 in band), against 17 and 1 (0.460) with 1.2 m and 0.5 m, and 11 and 14
    # (0.458) for the track's own velocity with 1.2 m and 0.5 m
    reacquire_max_gate_m: float = 0.8
    reacquire_dv_mps: float = 1.0  # and its velocity within this of the target's last
    ambiguity_m: float = 1.0  # another person within this of the candidate's distance: ambiguous, no one
    # mean leg widths must agree this well with the last measured (when both are known): a
    # test on top of the appearance model's, which learns the widths' spread and so grows
    # tolerant of a leg cluster that at times holds both legs (without it, over 40 seeds of
    # tools/follow_sim.py --camera: 9 runs with a wrong-target frame instead of 7)
    leg_width_tol_m: float = 0.06
    # Contest: someone else this near the target's track (another track, or a person candidate of
    # the frame's detections: people the tracker has no track for, a passer-by half hidden by the
    # target) and who is who is uncertain: the tracker's id slides onto the other person as their
    # legs mix (over 20 seeds of tools/follow_sim.py, most runs with a wrong-target frame began
    # so). While contested the track is not taken for the target (coast on the prediction); when
    # they part, it must be where the target went, moving as it moved, else its id is gone.
    # 0.8 before: over 20 seeds of tools/follow_sim.py (with reacquire_max_gate_m 1.2) 0.6 m gives 0.388
    # in band instead of 0.354 and 6 runs with a wrong-target frame instead of 7, no collision; 0.5 m:
    # 11 runs with a switch and 27 collisions with people. Following the track while contested when
    # it alone agrees with the prediction (position and velocity) raised in band to 0.37-0.41 but
    # the runs with a switch to 10-16: not done
    contest_m: float = 0.6
    # held by its own detection while it has no track (_by_detection): within this of the prediction
    # (growing as the verify gate), for at most detection_hold_s after its track was last seen
    detection_gate_m: float = 0.35
    detection_hold_s: float = 4.0
    contest_min_score: float = 0.3  # detections scored below this are clutter, not a rival
    own_m: float = 0.35  # a detection this near the target's track is the target's own
    verify_gate_m: float = 0.35  # after a contest: within this of the prediction ...
    verify_growth_mps: float = 0.3  # ... growing this much per second contested
    verify_dv_mps: float = 0.6  # ... and its velocity within this of the target's before
    verify_margin_m: float = 0.4  # ... or nearer the prediction than anyone else there by this
    suspect_s: float = 1.0  # a track that failed it is the target again after this long in the gate
    # ... unless the rival had a track too, and both are there when they part: who moves on as
    # who moved decides, when they moved at least apart_dv_mps apart and one pairing of the
    # tracks with the two fits better than the other by apart_margin_mps
    apart_dv_mps: float = 0.5
    apart_margin_mps: float = 0.4
    # they have parted when no one was next to the track for this long (a track that slid onto
    # the other person has no one else beside it either: waiting lets it leave the target's
    # predicted path by more than the verify gate). 0.5 s over 20 seeds of tools/follow_sim.py:
    # 12 runs with a wrong-target frame instead of 7 and 0.337 in band instead of 0.354: off
    part_s: float = 0.0
    # Appearance (vision/features.py TargetModel: body and face sizes from a camera, leg widths;
    # the paper's classification). A candidate whose features' match score is below
    # feature_reject is not the target; one scoring at least feature_accept on at least
    # feature_min_used features is, even beside someone nearly as near, when no one there
    # scores above feature_reject; and after a contest a track scoring that well on
    # feature_min_used features is the target even where its motion does not say so.
    feature_reject: float = 0.01
    feature_accept: float = 0.2
    feature_min_used: int = 3
    # Laser and camera positions of the target are fused (fuse_laser_vision) with these errors
    laser_std_m: float = 0.05
    stereo_range_std_1m_m: float = 0.012  # grows with the square of the range
    vision_bearing_std_rad: float = 0.01


@dataclass
class TrackView:
    """One track of a frame, in the SENSOR frame at the frame time."""

    id: int
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    leg_widths: tuple[float, ...] = ()  # optional appearance features
    features: dict[str, float] = field(default_factory=dict)  # optional (vision: body/face size)
    vision_xy: tuple[float, float] | None = None  # where a camera measured this person (sensor frame)


@dataclass
class Command:
    t_ns: int
    target_id: int | None  # None: no target held
    range_m: float  # the target's, in the sensor frame (NaN when none)
    bearing_rad: float
    v_mps: float
    w_radps: float
    state: str = "none"  # none | follow | coast | search


Pose = tuple[float, float, float]


def _to_world(pose: Pose, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return pose[0] + c * x - s * y, pose[1] + s * x + c * y


def _to_sensor(pose: Pose, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = x - pose[0], y - pose[1]
    return c * dx + s * dy, -s * dx + c * dy


def _rotate(yaw: float, vx: float, vy: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx - s * vy, s * vx + c * vy


def _shrink(e: float, tol: float) -> float:
    """Zero inside +-tol, linear outside: a deadband that is continuous (no jump at its edge)."""
    return e - max(-tol, min(tol, e))


def _to_segment(x: float, y: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance from (x, y) to the segment from (ax, ay) to (bx, by)."""
    dx, dy = bx - ax, by - ay
    n = dx * dx + dy * dy
    u = 0.0 if n == 0.0 else max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / n))
    return math.hypot(x - ax - u * dx, y - ay - u * dy)


def _mean(values: tuple[float, ...]) -> float | None:
    return sum(values) / len(values) if values else None


@dataclass
class _Memory:
    """The held target, in the world frame."""

    id: int
    x: float
    y: float
    vx: float
    vy: float
    seen_ns: int  # last seen: on its track, or by a detection of its own (_by_detection)
    leg_width: float | None  # the mean width of its legs when last measured
    others: set[int]  # tracks seen beside the target: other people, never the target
    lost_ns: int | None = None  # when it counted as lost (search started)
    gone_id: bool = False  # its track ended or jumped: only re-acquisition brings it back
    contested: bool = False  # someone else was next to its track: verify it when they part
    clear_ns: int | None = None  # since when no one is next to it (the contest ends after part_s)
    path: list[tuple[int, float, float]] = field(default_factory=list)  # its recent positions (t_ns, world x, y)
    model: TargetModel = field(default_factory=TargetModel)  # its appearance, learned while followed
    track_ns: int = 0  # last seen on a track (since then, only by detections)
    # its tracks that failed a verification after a contest -> since when each stays in the gate
    suspects: dict[int, int | None] = field(default_factory=dict)
    rivals: dict[int, tuple[float, float]] = field(default_factory=dict)  # contest: rival id -> its velocity then


@dataclass
class _Seen:
    """A track before the first pick: when and where (world) it was first seen, where it is, its path length."""

    t_ns: int
    x0: float
    y0: float
    x: float
    y: float
    path: float = 0.0
    last_ns: int = 0


def fuse_laser_vision(laser_xy: tuple[float, float], vision_xy: tuple[float, float],
                      p: FollowerParams) -> tuple[float, float]:
    """The target's position from the laser track and the camera's measurement of it, each
    weighted by its covariance (the product of the two Gaussians): the laser's is round
    (laser_std_m); stereo's is long along the line of sight, its range error growing with the
    square of the range (stereo_range_std_1m_m at 1 m) and its bearing error small
    (vision_bearing_std_rad). Near, the camera counts; far, the laser decides the range and
    the camera helps only across it."""
    lx, ly = laser_xy
    vx, vy = vision_xy
    r = max(math.hypot(vx, vy), 1e-3)
    u = np.array([vx, vy]) / r  # along the line of sight
    n = np.array([-u[1], u[0]])
    sr, st = p.stereo_range_std_1m_m * r * r, p.vision_bearing_std_rad * r
    inv_v = np.outer(u, u) / sr ** 2 + np.outer(n, n) / st ** 2
    inv_l = np.eye(2) / p.laser_std_m ** 2
    x = np.linalg.solve(inv_l + inv_v, inv_l @ np.array([lx, ly]) + inv_v @ np.array([vx, vy]))
    return float(x[0]), float(x[1])


def person_rows(xy: np.ndarray, score: np.ndarray, leg_widths: list) -> np.ndarray:
    """A frame's person detections as the follower's `people` rows: x, y, score and the widths
    of up to two legs (NaN where unknown)."""
    widths = np.full((len(score), 2), np.nan)
    for i, w in enumerate(leg_widths):
        widths[i, :len(w[:2])] = w[:2]
    return np.column_stack([np.asarray(xy, dtype=np.float64).reshape(-1, 2), score, widths])


def appearance(t: TrackView) -> np.ndarray:
    """A track's feature vector (vision/features.py FEATURES; NaN where not measured). Which
    leg is left changes with every step, so the two widths go narrower first."""
    f = t.features
    legs = tuple(sorted(t.leg_widths)) + (math.nan, math.nan)
    return feature_vector(f.get("body_w", math.nan), f.get("body_h", math.nan), f.get("face_w", math.nan),
                          f.get("face_h", math.nan), legs[0], legs[1])


def _walking_velocity(path: list[tuple[int, float, float]], track_v: tuple[float, float],
                      p: FollowerParams) -> tuple[float, float]:
    """The target's velocity from its own recent path (least-squares slope), not the track's
    latest estimate: that one swings with the gait (0 to 1.8 m/s for a person walking at 0.9
    in the simulator), and a prediction 2 s ahead on a swing lands metres off, where no
    re-acquisition can find the target. At most max_person_speed_mps."""
    vx, vy = track_v
    if len(path) >= 3 and (path[-1][0] - path[0][0]) / 1e9 >= p.velocity_min_span_s:
        t = np.array([q[0] for q in path], dtype=np.float64) / 1e9
        t -= t.mean()
        xy = np.array([(q[1], q[2]) for q in path])
        vx, vy = (t @ (xy - xy.mean(axis=0))) / float(t @ t)
    speed = math.hypot(vx, vy)
    if speed > p.max_person_speed_mps:
        vx, vy = vx * p.max_person_speed_mps / speed, vy * p.max_person_speed_mps / speed
    return float(vx), float(vy)


def choose_first(tracks: list[TrackView], p: FollowerParams) -> TrackView | None:
    """The contract's first target: the nearest person within +-30 deg ahead and 0.5-4 m."""
    best, best_r = None, math.inf
    for t in tracks:
        r, b = math.hypot(t.x, t.y), math.atan2(t.y, t.x)
        if p.pick_min_m <= r <= p.pick_max_m and abs(b) <= p.pick_bearing_rad and r < best_r:
            best, best_r = t, r
    return best


def path_clearance(obstacles: np.ndarray, half_width: float, exclude: tuple[float, float] | None,
                   exclude_r: float, footprint_front: float = 0.0) -> float:
    """Distance ahead to the nearest obstacle point in the straight corridor of the robot's
    width (inf: none); points within exclude_r of `exclude` (the target's legs) do not count,
    nor those nearer than footprint_front (on the robot itself)."""
    pts = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    if not len(pts):
        return math.inf
    keep = (pts[:, 0] > max(0.0, footprint_front)) & (np.abs(pts[:, 1]) <= half_width) & np.isfinite(pts).all(axis=1)
    if exclude is not None:
        keep &= np.hypot(pts[:, 0] - exclude[0], pts[:, 1] - exclude[1]) > exclude_r
    return float(pts[keep, 0].min()) if keep.any() else math.inf


class Follower:
    """One robot's follower: `step` once per frame, in time order."""

    def __init__(self, params: FollowerParams | None = None, target_id: int | None = None):
        self.p = params or FollowerParams()
        self.requested = target_id  # --target: wait for this id, never pick by the rule
        self.target: _Memory | None = None
        self.done = False  # a target was dropped and repick is off: hold no one from now on
        self.v = 0.0
        self.w = 0.0
        self.t_ns: int | None = None
        self.dead_reckoned: Pose = (0.0, 0.0, 0.0)  # the pose when none is given
        self.reacquired = 0  # how often the target came back on a new track
        self.switches_refused = 0  # frames with a plausible but ambiguous candidate
        self._blocked = False  # the latest law found an obstacle within the stop distance
        self.start_ns: int | None = None  # the first frame's time
        self.first_seen: dict[int, _Seen] = {}  # before a first pick: where each track was first seen
        # each track's recent path (t_ns, world x, y), velocity_window_s long
        self.paths: dict[int, list[tuple[int, float, float]]] = {}

    # -- the frame ---------------------------------------------------------------

    def step(self, t_ns: int, tracks: list[TrackView], obstacles: np.ndarray, pose: Pose | None = None,
             people: np.ndarray | None = None) -> Command:
        """One frame. `people` (optional, (N, 3) x, y, score in the sensor frame, or (N, 5) with
        the widths of two legs, NaN where unknown: `person_rows`): the frame's person candidates
        (detections), tracked or not, as rivals for the target's identity; each track gets the
        leg widths of its own detection (within own_m)."""
        p = self.p
        dt = 0.0 if self.t_ns is None else min(p.max_dt_s, max(0.0, (t_ns - self.t_ns) / 1e9))
        if pose is None:  # dead reckoning: the robot executed the last command for dt
            x, y, yaw = self.dead_reckoned
            x += self.v * dt * math.cos(yaw)
            y += self.v * dt * math.sin(yaw)
            pose = self.dead_reckoned = (x, y, yaw + self.w * dt)
        self.t_ns = t_ns
        if self.start_ns is None:
            self.start_ns = t_ns
        if people is not None and np.ndim(people) == 2 and np.shape(people)[1] >= 5:
            tracks = self._with_leg_widths(tracks, np.asarray(people, dtype=np.float64))
        seen = self._identify(t_ns, tracks, pose, people)
        m = self.target
        if m is not None:
            # the target's own track (while contested too) is not in the way; everyone else is
            mine = m.id if not m.gone_id else None
            if seen is not None:
                mine = seen.id
            obstacles = self._with_people_ahead(obstacles, [t for t in tracks if t.id != mine])
        if m is None:
            return self._command(t_ns, None, math.nan, math.nan, 0.0, 0.0, dt, "none")
        if seen is not None:
            x, y = seen.x, seen.y
            if seen.vision_xy is not None:
                x, y = fuse_laser_vision((x, y), seen.vision_xy, p)
            r, b = math.hypot(x, y), math.atan2(y, x)
            away = (seen.vx * seen.x + seen.vy * seen.y) / max(r, 1e-6)
            v, w = self._law(r, b, obstacles, (seen.x, seen.y), away)
            return self._command(t_ns, m.id, r, b, v, w, dt, "follow")
        hidden = (t_ns - m.seen_ns) / 1e9
        if hidden < p.lost_after_s:  # coast: steer at where it should be now
            px, py = self._predicted(m, t_ns)
            sx, sy = _to_sensor(pose, px, py)
            r, b = math.hypot(sx, sy), math.atan2(sy, sx)
            svx, svy = _rotate(-pose[2], m.vx, m.vy)
            v, w = self._law(r, b, obstacles, (sx, sy), (svx * sx + svy * sy) / max(r, 1e-6))
            return self._command(t_ns, m.id, r, b, v, w, dt, "coast")
        if m.lost_ns is None:
            m.lost_ns = t_ns
        if (t_ns - m.lost_ns) / 1e9 > p.search_for_s:
            self._drop()
            return self._command(t_ns, None, math.nan, math.nan, 0.0, 0.0, dt, "none")
        sx, sy = _to_sensor(pose, m.x, m.y)  # where it was last seen, from here
        r, b = math.hypot(sx, sy), math.atan2(sy, sx)
        w = math.copysign(p.search_w, b) if abs(b) > p.bearing_tol_rad / 2 else 0.0
        return self._command(t_ns, m.id, r, b, 0.0, w, dt, "search")

    # -- identity ----------------------------------------------------------------

    def _identify(self, t_ns: int, tracks: list[TrackView], pose: Pose,
                  people: np.ndarray | None = None) -> TrackView | None:
        """Update the held target from the frame's tracks; its track in this frame, if any."""
        hopped = self._hopped(t_ns, tracks, pose)
        if self.target is not None:
            # an id seen beside the target that now jumped is on someone new: perhaps the target
            # (the tracker hands ids about when people hide each other)
            self.target.others -= hopped
        if self.target is None and not self.done:
            first = self._first(t_ns, tracks, pose, people, hopped)
            if first is not None:
                self.target = self._remember(first, t_ns, pose, set())
                self.target.others = {t.id for t in tracks if t.id != first.id}
                return first
            return None
        m = self.target
        if m is None:
            return None
        mine = None if m.gone_id else next((t for t in tracks if t.id == m.id), None)
        if mine is not None and mine.id in hopped:
            # the id moved further than a person can since its last frame: it belongs to someone
            # else now. (Not "further than predicted": a target that stops while unseen for a
            # moment is far from a prediction that walked on, and still the target.)
            m.gone_id = True
            m.others.add(m.id)
            mine = None
        elif not m.gone_id and (t_ns - m.track_ns) / 1e9 >= self.p.lost_after_s:
            # a track missing from a frame is one the tracker did not match there (the detector
            # missed the legs), not one that ended: it comes back with the same id. Only a track
            # unseen until the target counts as lost has ended for the follower.
            m.gone_id = True
        if mine is not None and self._contested(mine, tracks, people):
            m.contested, m.clear_ns = True, None
            for t in tracks:  # the rivals with tracks, and how they moved when they met the target
                if t.id != mine.id and t.id not in m.rivals and math.hypot(t.x - mine.x, t.y - mine.y) < self.p.contest_m:
                    m.rivals[t.id] = self._velocity(t, pose)
            return None  # who is who is uncertain: coast on the prediction until they part
        if mine is not None and m.contested:
            m.clear_ns = t_ns if m.clear_ns is None else m.clear_ns
            if (t_ns - m.clear_ns) / 1e9 < self.p.part_s:
                return None  # not parted for long enough yet
            m.contested, m.clear_ns = False, None
            kept = self._kept_apart(m, t_ns, mine, tracks, pose)
            m.rivals = {}
            if kept is not None:
                if kept is not mine:
                    m.suspects[m.id] = None
                    self.reacquired += 1
                mine = kept
            elif not self._verified(m, t_ns, mine, tracks, pose, people):
                # perhaps the id went with the other person: only a re-acquisition brings the
                # target back. That may be this track again (it was not seen beside the target),
                # but only once it is clearly the nearest of those who met
                m.gone_id = True
                m.suspects[m.id] = None
                mine = None
        if mine is None:
            mine = self._reacquire(m, t_ns, tracks, pose, people)
            if mine is None:
                return self._by_detection(m, t_ns, tracks, pose, people)
            self.reacquired += 1
        # the people seen beside the target are others, never the target; ids that ended never
        # come back, so those alive now are all that needs remembering
        others = {t.id for t in tracks if t.id != mine.id}
        self.target = self._remember(mine, t_ns, pose, others)
        return mine

    def _hopped(self, t_ns: int, tracks: list[TrackView], pose: Pose) -> set[int]:
        """The tracks that moved further since their last frame than a person can: the tracker
        moved their ids onto something else (their paths start again)."""
        p = self.p
        out = set()
        now = {}
        for t in tracks:
            wx, wy = _to_world(pose, t.x, t.y)
            path = self.paths.get(t.id, [])
            if path and math.hypot(wx - path[-1][1], wy - path[-1][2]) > (
                    p.pick_jump_m + p.max_person_speed_mps * (t_ns - path[-1][0]) / 1e9):
                out.add(t.id)
                path = []
            now[t.id] = [q for q in path if (t_ns - q[0]) / 1e9 <= p.velocity_window_s] + [(t_ns, wx, wy)]
        # a track missing from a few frames keeps its path
        self.paths = {i: v for i, v in self.paths.items()
                      if (t_ns - v[-1][0]) / 1e9 <= p.lost_after_s and i not in now} | now
        return out

    def _velocity(self, t: TrackView, pose: Pose) -> tuple[float, float]:
        """A track's world velocity from its own recent path (the track's estimate swings with
        the gait)."""
        return _walking_velocity(self.paths.get(t.id, []), _rotate(pose[2], t.vx, t.vy), self.p)

    def _kept_apart(self, m: _Memory, t_ns: int, mine: TrackView, tracks: list[TrackView],
                    pose: Pose) -> TrackView | None:
        """After a contest with someone who had a track of their own, and both tracks still
        there: which one is the target now, by who moves on as who moved before they met (the
        target's velocity and each rival's, taken when the contest began). The target's own
        track when the ids kept to their people; the rival's track when the tracker swapped
        them; None when motion does not tell (they moved alike, or both tracks fit both), or
        the one it tells is not where the target could be, moving as it could (a third person's)."""
        p = self.p
        mv = self._velocity(mine, pose)
        best = None
        for t in tracks:
            pre = m.rivals.get(t.id)
            if t.id == mine.id or pre is None:
                continue
            if math.hypot(pre[0] - m.vx, pre[1] - m.vy) < p.apart_dv_mps:
                return None  # they walked alike: motion cannot tell them apart
            rv = self._velocity(t, pose)
            keep = math.hypot(mv[0] - m.vx, mv[1] - m.vy) + math.hypot(rv[0] - pre[0], rv[1] - pre[1])
            swap = math.hypot(mv[0] - pre[0], mv[1] - pre[1]) + math.hypot(rv[0] - m.vx, rv[1] - m.vy)
            if keep + p.apart_margin_mps < swap:
                best = best or mine
            elif swap + p.apart_margin_mps < keep and best is None:
                best = t
            else:
                return None
        if best is not None and (self._off(m, t_ns, *_to_world(pose, best.x, best.y)) > p.reacquire_max_gate_m
                                 or self._dv(m, best, pose) > p.reacquire_dv_mps):
            return None
        return best

    def _first(self, t_ns: int, tracks: list[TrackView], pose: Pose, people: np.ndarray | None,
               hopped: set[int]) -> TrackView | None:
        if self.requested is not None:
            return next((t for t in tracks if t.id == self.requested), None)
        p = self.p
        # a track missing from a few frames (not matched there) keeps its history
        self.first_seen = {i: v for i, v in self.first_seen.items() if (t_ns - v.last_ns) / 1e9 <= p.lost_after_s}
        persons = []
        for t in tracks:
            wx, wy = _to_world(pose, t.x, t.y)
            seen = self.first_seen.get(t.id)
            if seen is None or t.id in hopped:
                # new, or the tracker moved the id onto something else: its history says nothing of that
                seen = self.first_seen[t.id] = _Seen(t_ns, wx, wy, wx, wy, last_ns=t_ns)
            seen.path += math.hypot(wx - seen.x, wy - seen.y)
            seen.x, seen.y, seen.last_ns = wx, wy, t_ns
            age = (t_ns - seen.t_ns) / 1e9
            net = math.hypot(wx - seen.x0, wy - seen.y0)
            walks = age >= p.pick_track_s and net >= p.pick_moved_m and net >= p.pick_steady * seen.path
            if walks or age >= p.pick_standing_s:
                persons.append(t)
        assert self.start_ns is not None
        if (t_ns - self.start_ns) / 1e9 < p.pick_after_s:
            return None
        best = choose_first(persons, p)
        if best is not None and self._contested(best, tracks, people):
            return None  # someone right beside it: its track may slide onto them; pick once it is clear
        return best

    def _remember(self, t: TrackView, t_ns: int, pose: Pose, others: set[int], on_track: bool = True) -> _Memory:
        """The target as seen now: on its track `t`, or (on_track=False) at its own detection,
        when what is known of its tracks (gone or not, rivals, suspects) stays as it was."""
        wx, wy = _to_world(pose, t.x, t.y)
        vx, vy = _rotate(pose[2], t.vx, t.vy)
        old = self.target
        width = _mean(t.leg_widths)
        if width is None and old is not None:
            width = old.leg_width
        others.discard(t.id)
        path = [q for q in (old.path if old is not None else []) if (t_ns - q[0]) / 1e9 <= self.p.velocity_window_s]
        path.append((t_ns, wx, wy))
        vx, vy = _walking_velocity(path, (vx, vy), self.p)
        model = old.model if old is not None else TargetModel()
        model.learn(appearance(t))
        if not on_track:
            assert old is not None
            return _Memory(t.id, wx, wy, vx, vy, t_ns, width, others, gone_id=old.gone_id, path=path, model=model,
                           track_ns=old.track_ns, suspects=old.suspects, rivals=old.rivals)
        suspects = {i: v for i, v in old.suspects.items() if i != t.id} if old is not None else {}
        return _Memory(t.id, wx, wy, vx, vy, t_ns, width, others, path=path, model=model, track_ns=t_ns,
                       suspects=suspects)

    def _by_detection(self, m: _Memory, t_ns: int, tracks: list[TrackView], pose: Pose,
                      people: np.ndarray | None) -> TrackView | None:
        """The target without a track of its own in this frame, held by its detection: the one
        person candidate near its prediction, with no one else (track or candidate) near. The
        tracker is slow to start a track on a person whose legs score low (half hidden behind
        a passer-by, or standing among others) while the detections still mark them; up to
        detection_hold_s after its track was last seen (a chain of detections alone can slide
        onto clutter that stands where the target went)."""
        p = self.p
        if people is None or not len(people) or (t_ns - m.track_ns) / 1e9 > p.detection_hold_s:
            return None
        c = np.asarray(people, dtype=np.float64)
        c = c.reshape(-1, c.shape[-1] if c.ndim == 2 else 3)
        hidden = max(0.0, (t_ns - m.seen_ns) / 1e9)
        gate = min(p.reacquire_max_gate_m, p.detection_gate_m + p.verify_growth_mps * hidden)
        c = c[c[:, 2] >= p.contest_min_score]  # clutter is no one's detection
        if not len(c):
            return None
        d = np.array([self._off(m, t_ns, *_to_world(pose, float(x), float(y))) for x, y in c[:, :2]])
        j = int(np.argmin(d))
        if d[j] > gate:
            return None
        if np.any((d < d[j] + p.ambiguity_m) & (np.arange(len(d)) != j)):
            return None  # another candidate nearly as near: who is who is uncertain
        x, y = float(c[j, 0]), float(c[j, 1])
        if any(math.hypot(t.x - x, t.y - y) < p.ambiguity_m for t in tracks):
            return None  # someone with a track stands there (the target's old id may be on them)
        vx, vy = _rotate(-pose[2], m.vx, m.vy)
        seen = TrackView(m.id, x, y, vx, vy)
        self.target = self._remember(seen, t_ns, pose, m.others, on_track=False)
        return seen

    def _predicted(self, m: _Memory, t_ns: int) -> tuple[float, float]:
        dt = min(self.p.predict_for_s, max(0.0, (t_ns - m.seen_ns) / 1e9))
        return m.x + m.vx * dt, m.y + m.vy * dt

    def _reacquire(self, m: _Memory, t_ns: int, tracks: list[TrackView], pose: Pose,
                   people: np.ndarray | None = None) -> TrackView | None:
        """A new track where the target should be, like it, and no one else nearly as close."""
        p = self.p
        hidden = max(0.0, (t_ns - m.seen_ns) / 1e9)
        gate = min(p.reacquire_max_gate_m, p.reacquire_gate_m + p.reacquire_growth_mps * hidden)
        dist = {t.id: self._off(m, t_ns, *_to_world(pose, t.x, t.y)) for t in tracks}
        cands = [t for t in tracks if t.id not in m.others and dist[t.id] <= gate and self._alike(m, t, pose)]
        for t in tracks:  # a suspect stays out of the gate: its clock starts again
            if t.id in m.suspects and t not in cands:
                m.suspects[t.id] = None
        cands = [t for t in cands if t.id not in m.suspects or self._cleared(m, t_ns, t, tracks, pose, people)]
        if not cands:
            return None
        best = min(cands, key=lambda t: dist[t.id])
        rivals = [t for t in tracks if t.id != best.id and dist[t.id] < dist[best.id] + p.ambiguity_m]
        # untracked people count too (the target itself perhaps, its legs not yet a track);
        # the camera measures tracks only, so beside one of them no appearance can decide
        _, near = self._offs(m, t_ns, best, [], pose, people)
        if any(d < dist[best.id] + p.ambiguity_m for d in near):
            self.switches_refused += 1
            return None
        # beside someone nearly as near, only appearance tells: the target looks like itself
        # and everyone there is measured and looks unlike it
        if rivals and not (self._recognised(m, best) and all(self._unlike(m, t) for t in rivals)):
            self.switches_refused += 1
            return None
        m.gone_id = False
        return best

    def _with_leg_widths(self, tracks: list[TrackView], people: np.ndarray) -> list[TrackView]:
        if not len(people):
            return tracks
        out = []
        for t in tracks:
            d = np.hypot(people[:, 0] - t.x, people[:, 1] - t.y)
            j = int(np.argmin(d))
            w = tuple(float(x) for x in people[j, 3:5] if math.isfinite(x)) if d[j] <= self.p.own_m else ()
            out.append(dataclasses.replace(t, leg_widths=w) if w and not t.leg_widths else t)
        return out

    def _contested(self, mine: TrackView, tracks: list[TrackView], people: np.ndarray | None) -> bool:
        """Someone else next to the target's track: another track, or a person candidate that is
        not the target's own detection."""
        p = self.p
        if any(t.id != mine.id and math.hypot(t.x - mine.x, t.y - mine.y) < p.contest_m for t in tracks):
            return True
        if people is None or not len(people):
            return False
        c = np.asarray(people, dtype=np.float64)
        c = c.reshape(-1, c.shape[-1] if c.ndim == 2 else 3)
        d = np.hypot(c[:, 0] - mine.x, c[:, 1] - mine.y)
        return bool(np.any((d > p.own_m) & (d < p.contest_m) & (c[:, 2] >= p.contest_min_score)))

    def _verified(self, m: _Memory, t_ns: int, mine: TrackView, tracks: list[TrackView], pose: Pose,
                  people: np.ndarray | None) -> bool:
        """After a contest: the track is where the target should be by now (_off: walked on or
        stopped), moving as it moved, and no one else (track or person candidate) is nearer
        that; or it is clearly the nearest of everyone there (the prediction drifts when the
        target turns while the other passes: the other is then further off still)."""
        p = self.p
        if self._unlike(m, mine):
            return False
        if self._recognised(m, mine):
            return True  # it looks like the target: whatever its motion says
        d_mine, rivals = self._offs(m, t_ns, mine, tracks, pose, people)
        if rivals and min(rivals) <= d_mine:
            return False
        if self._clearly_nearest(m, mine, d_mine, rivals, pose):
            return True
        hidden = max(0.0, (t_ns - m.seen_ns) / 1e9)
        gate = min(p.reacquire_max_gate_m, p.verify_gate_m + p.verify_growth_mps * hidden)
        return d_mine <= gate and self._moves_as(m, mine, pose)

    def _offs(self, m: _Memory, t_ns: int, mine: TrackView, tracks: list[TrackView], pose: Pose,
              people: np.ndarray | None) -> tuple[float, list[float]]:
        """How far `mine` and every other track and person candidate (not its own detection)
        are from where the target should be (_off)."""
        def off(x: float, y: float) -> float:
            return self._off(m, t_ns, *_to_world(pose, x, y))

        rivals = [off(t.x, t.y) for t in tracks if t.id != mine.id]
        if people is not None and len(people):
            c = np.asarray(people, dtype=np.float64)
            c = c.reshape(-1, c.shape[-1] if c.ndim == 2 else 3)
            own = np.hypot(c[:, 0] - mine.x, c[:, 1] - mine.y) <= self.p.own_m
            rivals += [off(float(x), float(y)) for x, y in c[~own, :2]]
        return off(mine.x, mine.y), rivals

    def _clearly_nearest(self, m: _Memory, mine: TrackView, d_mine: float, rivals: list[float], pose: Pose) -> bool:
        """Of those who met, `mine` is clearly the one where the target should be (`_offs`: its
        distance from that, and everyone else's): within reacquire_max_gate_m of it, moving
        about as the target did, and nearer it by verify_margin_m than every other track and
        person candidate there (at least one, within the gate plus the margin: with no one else
        about this says nothing, nor does someone far off)."""
        p = self.p
        if d_mine > p.reacquire_max_gate_m or self._dv(m, mine, pose) > p.reacquire_dv_mps:
            return False
        met = [d for d in rivals if d <= p.reacquire_max_gate_m + p.verify_margin_m]
        return bool(met) and all(d_mine + p.verify_margin_m < d for d in met)

    def _cleared(self, m: _Memory, t_ns: int, t: TrackView, tracks: list[TrackView], pose: Pose,
                 people: np.ndarray | None) -> bool:
        """A suspect (its verification failed) is the target again when it is clearly the nearest
        of those who met, or has stayed where the target should be (within the re-acquisition
        gate) for suspect_s: one that slid onto someone else leaves the target's path soon."""
        p = self.p
        if self._clearly_nearest(m, t, *self._offs(m, t_ns, t, tracks, pose, people), pose):
            return True
        since = m.suspects.get(t.id)
        if since is None:
            m.suspects[t.id] = since = t_ns
        return (t_ns - since) / 1e9 >= p.suspect_s

    def _off(self, m: _Memory, t_ns: int, wx: float, wy: float) -> float:
        """How far a world point is from where the target should be: from the segment between
        where it was last seen and where its velocity takes it by now. A person either walks
        on or stops (to talk, at a door, while someone passes), and a prediction that only
        walks on runs away from one who stopped."""
        d = _to_segment(wx, wy, m.x, m.y, *self._predicted(m, t_ns))
        if math.hypot(m.vx, m.vy) < self.p.standing_mps:
            # one who stood may have set off, in any direction
            d = max(0.0, d - min(self.p.start_max_m, self.p.start_mps * max(0.0, (t_ns - m.seen_ns) / 1e9)))
        return d

    def _dv(self, m: _Memory, t: TrackView, pose: Pose) -> float:
        """How far a track's velocity is from the target's, walking on or stopped (_off); from
        one who stood, any walk is near."""
        vx, vy = _rotate(pose[2], t.vx, t.vy)
        if math.hypot(m.vx, m.vy) < self.p.standing_mps:
            return max(0.0, math.hypot(vx, vy) - self.p.start_max_mps)
        return _to_segment(vx, vy, 0.0, 0.0, m.vx, m.vy)

    def _moves_as(self, m: _Memory, t: TrackView, pose: Pose) -> bool:
        return self._dv(m, t, pose) <= self.p.verify_dv_mps

    def _alike(self, m: _Memory, t: TrackView, pose: Pose) -> bool:
        p = self.p
        if self._dv(m, t, pose) > p.reacquire_dv_mps:
            return False
        width = _mean(t.leg_widths)
        if width is not None and m.leg_width is not None and abs(width - m.leg_width) > p.leg_width_tol_m:
            return False
        return not self._unlike(m, t)

    def _looks(self, m: _Memory, t: TrackView, camera_only: bool = False) -> Match:
        x = appearance(t)
        if camera_only:
            x[4:] = math.nan
        return m.model.match(x)

    def _unlike(self, m: _Memory, t: TrackView) -> bool:
        got = self._looks(m, t)
        return got.features_used > 0 and got.score < self.p.feature_reject

    def _recognised(self, m: _Memory, t: TrackView) -> bool:
        # by the camera's sizes only: leg widths (one leg cluster, or both legs' points in one
        # when they are close) rule people out but are too loose to say who someone is (over
        # 40 seeds of tools/follow_sim.py --camera, counting them here: 10 runs with a
        # wrong-target frame instead of 6)
        got = self._looks(m, t, camera_only=True)
        return got.features_used >= self.p.feature_min_used and got.score >= self.p.feature_accept

    def _drop(self) -> None:
        self.target = None
        self.requested = None
        self.done = not self.p.repick

    # -- control -----------------------------------------------------------------

    def _with_people_ahead(self, obstacles: np.ndarray, others: list[TrackView]) -> np.ndarray:
        """The scan points plus where the other people will be, relative to the robot driving
        on at its speed, within people_horizon_s: the robot slows for someone about to cross
        its path before the legs are in it (stopping then is too late)."""
        pts = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
        if not others or self.p.people_horizon_s <= 0:
            return pts
        xy = np.array([[t.x, t.y] for t in others])
        rel = np.array([[t.vx - self.v, t.vy] for t in others])
        steps = np.linspace(0.25, 1.0, 4)[:, None, None] * self.p.people_horizon_s
        return np.vstack([pts, (xy[None] + steps * rel[None]).reshape(-1, 2)])

    def _law(self, r: float, b: float, obstacles: np.ndarray, target_xy: tuple[float, float],
             away_mps: float = 0.0) -> tuple[float, float]:
        """Desired (v, w) before the rate limits: v from the range error plus the target's speed
        away from the robot (a proportional law alone lags a walker by speed / k_v), only while
        facing the target; w from the bearing; v capped by the clearance of the path."""
        p = self.p
        ff = p.feed_forward * max(0.0, away_mps)
        v = (p.k_v * _shrink(r - p.distance_m, p.tolerance_m / 2) + ff) * max(0.0, math.cos(b))
        w = p.k_w * _shrink(b, p.bearing_tol_rad / 2)
        clear = path_clearance(obstacles, p.robot_half_width_m, target_xy, p.target_clearance_m, p.footprint_front_m)
        if clear <= p.stop_distance_m:
            v = min(v, 0.0)
        elif clear < p.slow_distance_m:
            v = min(v, p.max_v * (clear - p.stop_distance_m) / (p.slow_distance_m - p.stop_distance_m))
        self._blocked = clear <= p.stop_distance_m
        return v, w

    def _command(self, t_ns: int, target: int | None, r: float, b: float, v: float, w: float, dt: float,
                 state: str) -> Command:
        p = self.p
        v = max(-p.max_back_v, min(p.max_v, v))
        w = max(-p.max_w, min(p.max_w, w))
        dv, dw = p.max_acc * dt, p.max_w_acc * dt
        blocked = self._blocked and state in ("follow", "coast")
        self._blocked = False
        if blocked and self.v > 0.0:
            self.v = min(self.v, max(v, 0.0))  # an obstacle within the stop distance: stop now, not gently
        else:
            self.v = max(self.v - dv, min(self.v + dv, v))
        self.w = max(self.w - dw, min(self.w + dw, w))
        return Command(t_ns, target, r, b, self.v, self.w, state)
