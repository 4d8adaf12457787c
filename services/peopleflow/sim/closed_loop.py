"""Closed-loop following in the simulator: scan -> peopleflow's stages -> follower -> robot.

`run_follow(rs, duration_s, seed=0, follower=None, detector=None) -> FollowResult`:
the robot of a follow scenario (`robot_scene.follow_corridor`: a target person starts
2.5 m ahead and walks a route with turns and stops, the crowd crosses between them) is
driven by a follower. At every scan:

1. the scan and the odometry at its stamp go through peopleflow's own stages in-process
   (`OnlineTracker`: chain.Chain = SensorStage -> FusionStage -> TrackingStage, the same
   messages `run` exchanges, with a robot site's defaults: the "patterns" detector, the
   self mask, the local map and pipeline.MOBILE_TRACKING; `detector=` names another), giving the tracks of that frame in the SENSOR frame;
2. the follower gets them: `follower.step(t_ns, tracks: list[TrackView], obstacles (N, 2)
   scan points in the sensor frame, pose=laser pose in the odometry frame) -> Command`
   (peopleflow.algorithms.follower.Follower by default; anything with that `step`), and
   `people=` the frame's person candidates (detections, sensor frame: follower.person_rows,
   x, y, score and leg widths); the points are the whole scan, those on the robot itself
   (its frame legs) included, as a robot's laser gives them: the follower ignores its own
   footprint;
3. the robot executes (v, w) until the next scan (limits in robot.RobotParams).

Metrics (`FollowResult`), over the frames while the target is in the scene: fraction of
time the TRUE distance laser-target is within 2.5 +- 0.5 m (`in_band`), collisions with
people and obstacles, frames on which the follower's target was another person (the
position it reports within 0.75 m of someone else and not of the target, on frames it sees
its target, on a track or by its detection, not while it coasts or searches: `wrong_frames`,
`switched` when any), and `lost_s`: time with no target held or the one seen not the target.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .. import jit, messages
from ..io.records import Odom, Scan
from . import camera_model
from .robot import compose
from .robot_scene import RobotScenario
from .robot_sim import iter_robot_simulation

BAND_M = (2.0, 3.0)
MATCH_M = 0.75


class FollowerLike(Protocol):
    def step(self, t_ns: int, tracks: list, obstacles: np.ndarray, pose: Any = None, people: Any = None) -> Any: ...


# A site file's default detector for a mobile sensor (config.py: a sensor with an odom_topic).
MOBILE_DETECTOR = "patterns"


class _MobileSite:
    """What Params.from_site reads of a site whose reference laser is on a robot and whose file
    sets no parameters: the closed loop runs with a real robot site's defaults (the mobile
    tracker parameters, pipeline.MOBILE_TRACKING), not with hand-picked ones."""

    class reference:  # noqa: N801 - the attribute Params.from_site reads
        mobile = True

    @staticmethod
    def params(_table: str) -> dict[str, Any]:
        return {}


class OnlineTracker:
    """peopleflow's stages for one mobile laser, fed one scan at a time, with the defaults of a
    robot's site file (detector and tracker parameters) unless a detector is named."""

    def __init__(self, mount: tuple[float, float, float], range_max: float, detector: str | None = None,
                 leg_model: Any = None) -> None:
        jit.configure_cache()
        from ..algorithms.detectors import make_detector
        from ..algorithms.pipeline import Params, SensorCal, SensorStage
        from ..chain import Chain

        detector = detector or MOBILE_DETECTOR
        self.params = Params.from_site(_MobileSite())
        model = leg_model if detector == "boosted" else None
        det = make_detector(detector, self.params.fusion_table, model, range_max)
        stage = SensorStage("laser", det, SensorCal(*mount, 0.0), mobile=True)
        self.mount = mount
        self.chain = Chain({"laser": stage}, "laser", (), self.params)
        self.poses: dict[int, tuple[float, float, float]] = {}  # stamp -> laser pose (odom frame)
        self.people = np.zeros((0, 5))  # the latest tracks frame's person candidates (follower.person_rows)

    def step(self, scan: Scan, odom: Odom) -> tuple[int, list[dict]] | None:
        """Feed one scan (and the odometry at its stamp); the newest tracks frame that came
        out, as (stamp_ns, tracks with sx, sy and sensor-axes velocities), or None. The person
        candidates of that frame's detections (follower.person_rows, sensor frame) are in `people`."""
        self.poses[odom.stamp_ns] = compose((odom.x, odom.y, odom.yaw), self.mount)
        self.chain.add_odom("laser", odom)
        self.chain.add_scan("laser", scan)
        latest = None
        from ..algorithms.follower import person_rows

        dets: dict[int, np.ndarray] = {}
        for kind, payload in self.chain.published:
            if kind == "tracks":
                latest = messages.decode(payload, check=False)
            elif kind == "detections":
                d = messages.decode(payload, check=False)
                own = [c for c in d["detections"] if "sx" in c]
                dets[int(d["stamp_ns"])] = person_rows(np.array([(c["sx"], c["sy"]) for c in own]),
                                                       np.array([c["score"] for c in own]),
                                                       [c.get("leg_widths", ()) for c in own])
        self.chain.published.clear()  # a long loop keeps nothing it has read
        if latest is None:
            return None
        stamp = int(latest["stamp_ns"])
        self.people = dets.get(stamp, np.zeros((0, 5)))
        yaw = self.poses.get(stamp, compose((odom.x, odom.y, odom.yaw), self.mount))[2]
        c, s = math.cos(yaw), math.sin(yaw)
        out = []
        for t in latest["tracks"]:
            if "sx" not in t:
                continue
            out.append({"id": int(t["id"]), "x": float(t["sx"]), "y": float(t["sy"]),
                        "vx": c * t["vx"] + s * t["vy"], "vy": -s * t["vx"] + c * t["vy"]})
        for k in [k for k in self.poses if k < stamp - 2_000_000_000]:
            del self.poses[k]
        return stamp, out


def scan_points(scan: Scan) -> np.ndarray:
    a = scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))
    r = scan.ranges.astype(np.float64)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


@dataclass
class FollowResult:
    seed: int
    frames: int = 0  # frames while the target was in the scene
    in_band: float = float("nan")
    collisions_people: int = 0
    collisions_people_at_rest: int = 0  # of those, begun while the robot stood still
    collisions_obstacles: int = 0
    wrong_frames: int = 0
    lost_s: float = 0.0
    followed_s: float = 0.0
    mean_distance: float = float("nan")
    distances: list[float] = field(default_factory=list, repr=False)

    @property
    def switched(self) -> bool:
        return self.wrong_frames > 0


def default_follower() -> FollowerLike:
    from ..algorithms.follower import Follower

    return Follower()


def run_follow(rs: RobotScenario, duration_s: float, seed: int = 0, follower: FollowerLike | None = None,
               detector: str | None = None, camera: bool = False,
               on_truth: Callable[[dict[str, np.ndarray]], None] | None = None) -> FollowResult:
    """One closed-loop run (see the module docstring). `camera`: the robot has a stereo camera
    too (sim/camera_model.py): each frame's tracks get the appearance features the vision
    stage would give them, from the camera's view of the frame before (a frame's latency).
    `on_truth`: called with each frame's truth after the follower's step (for diagnostics: a
    follower told who the target is, to measure what identity costs)."""
    if rs.target is None:
        raise ValueError(f"scenario {rs.name!r} has no target person (use robot_scene.follow_corridor)")
    from ..algorithms.follower import TrackView
    from ..vision.seen import give

    follower = follower or default_follower()
    tracker = OnlineTracker(rs.robot.mount, float(rs.laser.range_max), detector)
    state: dict[str, Any] = {"cmd": None, "tracks": [], "seen": []}
    camera_rng = np.random.default_rng(np.random.SeedSequence([seed, 31]))

    def controller(t_s: float, scan: Scan, odom: Odom) -> tuple[float, float]:
        got = tracker.step(scan, odom)
        tracks = got[1] if got is not None else []
        state["tracks"] = tracks
        views = [TrackView(t["id"], t["x"], t["y"], t["vx"], t["vy"]) for t in tracks]
        if camera:
            views, _ = give(views, [state["seen"]])
        pose = compose((odom.x, odom.y, odom.yaw), rs.robot.mount)
        obstacles = scan_points(scan)  # as recorded: the robot's own frame legs included (the follower's footprint)
        people = tracker.people if got is not None else np.zeros((0, 5))
        cmd = follower.step(scan.stamp_ns, views, obstacles, pose=pose, people=people)
        state["cmd"] = cmd
        return float(cmd.v_mps), float(cmd.w_radps)

    res = FollowResult(seed)
    period = rs.laser.period_s
    last = None
    for fr in iter_robot_simulation(rs, duration_s, seed, controller):
        last = fr
        tr = fr.truth
        if camera:
            state["seen"] = camera_model.observe(tr, camera_rng, seed)
        if on_truth is not None:
            on_truth(tr)
        is_t = tr["target"]
        if not is_t.any():
            if res.frames:
                break  # the target has left the corridor: the run is over
            continue
        res.frames += 1
        tx, ty = float(tr["x"][is_t][0]), float(tr["y"][is_t][0])
        d = math.hypot(tx, ty)
        res.distances.append(d)
        cmd = state["cmd"]
        on_target = False
        if cmd is not None and cmd.target_id is not None:
            # only a target the follower sees steers the robot (its track, or its detection
            # while it has none): while coasting or searching it steers at a prediction
            if cmd.state == "follow":
                hx, hy = cmd.range_m * math.cos(cmd.bearing_rad), cmd.range_m * math.sin(cmd.bearing_rad)
                dist = np.hypot(tr["x"] - hx, tr["y"] - hy)
                on_target = math.hypot(tx - hx, ty - hy) <= MATCH_M
                others = dist[~is_t]
                if not on_target and len(others) and float(others.min()) <= MATCH_M:
                    res.wrong_frames += 1
            elif cmd.state == "coast":
                on_target = True  # briefly unseen, still held: not lost yet
        if on_target:
            res.followed_s += period
        else:
            res.lost_s += period
    if res.distances:
        dd = np.array(res.distances)
        res.in_band = float(np.mean((dd >= BAND_M[0]) & (dd <= BAND_M[1])))
        res.mean_distance = float(dd.mean())
    if last is not None:
        res.collisions_people = last.collisions.people
        res.collisions_people_at_rest = last.collisions.people_at_rest
        res.collisions_obstacles = last.collisions.obstacles
    return res
