"""Run a robot scenario: the robot drives, the crowd walks, the laser scans from the robot.

`iter_robot_simulation(rs, duration_s, seed=0, controller=None) -> Iterator[RobotFrame]`
yields one frame per scan, in time order. Between scans the world advances in ticks of
the odometry rate (the robot integrates its command, odometry records what the wheels say;
those records come with the next frame). Without a controller the scripted driver drives
`rs.route`; with one, `controller(t_s, scan, odom) -> (v, w)` is called at every scan with
that scan and the latest odometry, and the robot executes its command until the next scan.

Truth per frame is in the SENSOR frame (x forward, counter-clockwise, at the laser's true
pose at the scan): per person pid, x, y, vx, vy (world velocity in the sensor's axes),
heading, stopped, beams (returns on the person's legs in this scan), plus world x, y. A
person counts as visible while `beams` >= 3 (see evaluation.mark_visible).

Collisions: a person's leg or an obstacle closer to the robot's centre than its radius
(plus the leg's or pillar's radius) starts a collision; one more once they are apart again.
Those with people that begin while the robot stands still (|v| < 0.05 m/s, |w| < 0.1 rad/s)
are counted apart too (`people_at_rest`): the crowd keeps off the robot's square as off a
wall, body centres 0.15 m from it, so a passer-by's stepping leg can brush a robot at rest,
unless the scenario gives the robot room (`RobotScenario.crowd_clearance_m`: the square
that much wider).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from ..io.records import Odom, Scan
from .crowd import Crowd
from .geometry import nearest_on_segments
from .robot import (
    Controller,
    DiffDrive,
    Odometry,
    ScriptedDriver,
    free_ahead,
    moving_lidar,
    obstacle_points,
    to_frame,
)
from .robot_scene import RobotScenario

MIN_VISIBLE_BEAMS = 3


@dataclass
class Collisions:
    people: int = 0
    obstacles: int = 0
    contact_s: float = 0.0  # time in contact with anything
    people_at_rest: int = 0  # of `people`: begun while the robot stood still (someone walked into it)
    _touching: set = field(default_factory=set)

    def update(self, touching: set, dt: float, at_rest: bool = False) -> None:
        for k in touching - self._touching:
            if isinstance(k, str):
                self.obstacles += 1
            else:
                self.people += 1
                self.people_at_rest += at_rest
        if touching:
            self.contact_s += dt
        self._touching = set(touching)

    @property
    def total(self) -> int:
        return self.people + self.obstacles


@dataclass
class RobotFrame:
    t_s: float
    scan: Scan
    hits: np.ndarray  # per beam: pid of the person hit, 0 = none (-1: the robot's own frame)
    odoms: list[Odom]  # odometry records since the previous frame (stamps <= the scan's)
    pose: tuple[float, float, float]  # the robot's true pose (world)
    laser_pose: tuple[float, float, float]  # the laser's true pose (world)
    odom: Odom  # latest odometry at the scan
    truth: dict[str, np.ndarray]  # sensor-frame truth (see the module docstring)
    collisions: Collisions
    command: tuple[float, float] = (0.0, 0.0)


def _touching(robot: DiffDrive, crowd: Crowd, world_segments: np.ndarray, circles: np.ndarray,
              radii: np.ndarray) -> set:
    r = robot.params.radius_m
    out: set = set()
    centres, leg_r, owner = crowd.leg_circles()
    if len(centres):
        d = np.hypot(centres[:, 0] - robot.x, centres[:, 1] - robot.y) - leg_r
        out |= {int(p) for p in owner[d < r]}
    if len(circles):
        d = np.hypot(circles[:, 0] - robot.x, circles[:, 1] - robot.y) - radii
        out |= {f"c{k}" for k in np.flatnonzero(d < r)}
    if len(world_segments):
        near = nearest_on_segments(np.array([[robot.x, robot.y]]), world_segments)[0]
        d = np.hypot(near[:, 0] - robot.x, near[:, 1] - robot.y)
        out |= {f"s{k}" for k in np.flatnonzero(d < r)}
    return out


def _add_target(crowd: Crowd, rs: RobotScenario) -> int:
    """The person to follow, `ahead_m` in front of the robot, walking the target route. Who of
    the warm-up crowd stands between them, or as near in front of the robot, leaves first: a
    user starts a follower behind its target with no one nearer ahead (the first target is the
    nearest person ahead, interfaces.md section 4), not with someone standing at its bumper."""
    tg = rs.target
    assert tg is not None
    x, y, yaw = rs.start
    dx, dy = crowd.pos[:crowd.n, 0] - x, crowd.pos[:crowd.n, 1] - y
    ahead = dx * math.cos(yaw) + dy * math.sin(yaw)
    side = -dx * math.sin(yaw) + dy * math.cos(yaw)
    # the follower's window (+-30 deg, to 4 m) with a margin, up to just beyond the target
    in_window = (ahead > 0.0) & (ahead < tg.ahead_m + 0.5) & (np.abs(side) < 0.3 + ahead * math.tan(math.radians(40)))
    if in_window.any():
        crowd._remove(~in_window)
    pos = np.array([x + tg.ahead_m * math.cos(yaw), y + tg.ahead_m * math.sin(yaw)])
    i = crowd._add(pos, yaw, tg.speed, -1, 0.0, list(tg.route), "east")
    crowd.vel[i] = 0.0  # standing, waiting for the robot, when it all starts
    return int(crowd.pid[i])


def iter_robot_simulation(rs: RobotScenario, duration_s: float, seed: int = 0,
                          controller: Controller | None = None) -> Iterator[RobotFrame]:
    """Stream the frames of a robot run (see the module docstring)."""
    sc = rs.scenario
    ss = np.random.SeedSequence([seed, 1])
    crowd_seed, laser_seed, odom_seed = ss.spawn(3)
    crowd = Crowd(sc, np.random.default_rng(crowd_seed), start_s=-float(sc.warmup_s))
    base_obstacles = np.vstack([crowd.obstacles, rs.people_obstacles.reshape(-1, 4)])
    robot = DiffDrive(rs.robot, *rs.start)
    # People keep off the robot from the start (the warm-up crowd included).
    crowd.obstacles = np.vstack([base_obstacles, robot.body_segments(rs.crowd_clearance_m)])
    crowd.advance(0.0)
    target_pid = _add_target(crowd, rs) if rs.target is not None else 0
    odometry = Odometry(rs.robot, np.random.default_rng(odom_seed))
    lidar = moving_lidar(rs.laser, sc.world, sc.start_epoch_ms, np.random.default_rng(laser_seed))
    driver = ScriptedDriver(list(rs.route), cruise=rs.cruise) if controller is None else None
    collisions = Collisions()
    epoch_ns = int(sc.start_epoch_ms) * 1_000_000
    dt = 1.0 / rs.odom_rate_hz
    scan_period = lidar.spec.period_s
    world = sc.world
    seen_segments = world.segments
    static_points = obstacle_points(seen_segments, world.circles) if driver is not None else np.zeros((0, 2))
    t = 0.0
    tick = 0  # odometry ticks done: the next is at (tick + 1) * dt
    cmd = (0.0, 0.0)
    last_odom = odometry.record(epoch_ns)
    odoms: list[Odom] = [last_odom]
    k = 0
    while True:
        t_scan = k * scan_period + float(lidar.spec.phase_s or 0.0)
        if t_scan >= duration_s:
            return
        # Up to the scan in steps that end on the odometry's 1 / rate grid (one record each).
        while t < t_scan - 1e-9:
            t_next = min((tick + 1) * dt, t_scan)
            if driver is not None:
                people = crowd.pos[:crowd.n]
                blocked = free_ahead(robot.pose, rs.robot.radius_m, people, static_points)
                cmd = driver.command(t, robot.pose, blocked)
            robot.step(*cmd, t_next - t)
            odometry.step(robot.v, robot.w, t_next - t)
            at_rest = abs(robot.v) < 0.05 and abs(robot.w) < 0.1
            collisions.update(_touching(robot, crowd, seen_segments, world.circles, world.radii), t_next - t, at_rest)
            t = t_next
            crowd.obstacles = np.vstack([base_obstacles, robot.body_segments(rs.crowd_clearance_m)])
            crowd.advance(t)
            if t >= (tick + 1) * dt - 1e-9:
                tick += 1
                last_odom = odometry.record(epoch_ns + int(round(t * 1e3)) * 1_000_000)
                odoms.append(last_odom)
        # Whole milliseconds, as the logging hosts of the other simulated sensors write.
        stamp = epoch_ns + int(round(t_scan * 1e3)) * 1_000_000
        if last_odom.stamp_ns < stamp:
            # The base's driver also reports the pose at the scan (what a scan waits for).
            last_odom = odometry.record(stamp)
            odoms.append(last_odom)
        lp = robot.laser_pose()
        lidar.move_to(*lp)
        centres, radii, owner = crowd.leg_circles()
        fc, fr = robot.frame_circles()
        ranges, hit = lidar.measure(np.vstack([centres, fc]), np.concatenate([radii, fr]))
        own = np.concatenate([owner, np.full(len(fc), -1, dtype=np.int64)])
        hits = np.where(hit >= 0, own[np.maximum(hit, 0)] if len(own) else 0, 0)
        spec = lidar.spec
        scan = Scan(stamp_ns=stamp, angle_min=spec.angle_min, angle_increment=spec.angle_increment, ranges=ranges,
                    range_max=float(spec.range_max), range_min=float(spec.range_min), line=k + 1)
        snap = crowd.snapshot()
        person_hits = hit[(hit >= 0) & (hit < len(owner))]
        beams = np.bincount(person_hits // 2, minlength=crowd.n)[:crowd.n]
        xy = to_frame(np.column_stack([snap["x"], snap["y"]]), lp)
        c, s = math.cos(lp[2]), math.sin(lp[2])
        truth = {
            "pid": snap["pid"], "x": xy[:, 0], "y": xy[:, 1],
            "vx": c * snap["vx"] + s * snap["vy"], "vy": -s * snap["vx"] + c * snap["vy"],
            "heading": np.remainder(snap["heading"] - lp[2] + np.pi, 2 * np.pi) - np.pi,
            "stopped": snap["stopped"], "beams": beams.astype(np.int64),
            "wx": snap["x"], "wy": snap["y"], "target": snap["pid"] == target_pid,
        }
        frame = RobotFrame(t_scan, scan, hits, odoms, robot.pose, lp, last_odom, truth, collisions, cmd)
        odoms = []
        if controller is not None:
            cmd = controller(t_scan, scan, last_odom)
            frame.command = cmd
        yield frame
        k += 1
