"""Closed-loop following in the simulator: scan -> peopleflow's stages -> follower -> robot."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from peopleflow.sim.closed_loop import run_follow
from peopleflow.sim.robot_scene import follow_corridor


@dataclass
class Cmd:
    t_ns: int
    target_id: int | None
    range_m: float
    bearing_rad: float
    v_mps: float
    w_radps: float
    state: str = "follow"


class NearestAhead:
    """A stand-in follower: holds the track nearest to where its target was (first: the
    nearest one ahead), keeps 2.5 m with a proportional law plus the target's speed."""

    def __init__(self) -> None:
        self.target: int | None = None
        self.last = (2.5, 0.0)

    def step(self, t_ns: int, tracks: list, obstacles: np.ndarray, pose=None, people=None) -> Cmd:  # noqa: ANN001
        mine = [t for t in tracks if t.id == self.target]
        if not mine:
            near = [t for t in tracks if t.x > 0.5 and math.hypot(t.x - self.last[0], t.y - self.last[1]) < 1.0]
            mine = sorted(near, key=lambda t: math.hypot(t.x - self.last[0], t.y - self.last[1]))[:1]
        if not mine:
            return Cmd(t_ns, None, math.nan, math.nan, 0.0, 0.0, "none")
        t = mine[0]
        self.target, self.last = t.id, (t.x, t.y)
        r, b = math.hypot(t.x, t.y), math.atan2(t.y, t.x)
        v = max(0.0, 0.8 * (r - 2.5) + max(0.0, t.vx)) * max(0.0, math.cos(b))
        return Cmd(t_ns, t.id, r, b, v, 1.5 * b)


def test_a_short_closed_loop_run_follows_the_target():
    rs = follow_corridor(2)
    res = run_follow(rs, 20.0, seed=2, follower=NearestAhead())
    assert res.frames >= 0.9 * 20.0 * rs.laser.rate_hz, "the target stays in the scene for the whole run"
    start = res.distances[0]
    assert 2.0 < start < 3.0, "the target starts ~2.5 m ahead"
    # The robot drives after the target (who walks ~15 m in 20 s): it does not fall far behind.
    assert max(res.distances) < 6.0, max(res.distances)
    assert res.in_band > 0.2 and res.followed_s > 0.5 * (res.followed_s + res.lost_s), res
    assert res.collisions_obstacles == 0


@pytest.mark.parametrize("camera", [False, True], ids=["laser", "laser+camera"])
def test_the_follower_follows_the_target_from_the_start_through_the_stages(camera: bool):
    """peopleflow's follower in the loop, the scan as the laser gives it (the robot's own frame
    legs in it), with or without a camera: it picks the target, not the chair row beside it,
    drives after it and keeps it in the band most of the time, without taking anyone else for it."""
    rs = follow_corridor(4)
    res = run_follow(rs, 20.0, seed=4, camera=camera)
    assert res.wrong_frames == 0 and res.collisions_obstacles == 0, res
    assert res.followed_s > 0.8 * (res.followed_s + res.lost_s), res
    assert res.in_band > 0.5 and max(res.distances) < 4.0, res
