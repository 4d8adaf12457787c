"""Simulated people: arrivals through portals, routes, groups, stops and a two-leg gait.

`Crowd(scenario, rng)` holds every person present as struct-of-arrays (numpy) so one
`advance(t)` moves everyone at once. Model, in short:

- Arrivals: a Poisson process of `arrivals_per_min` groups; a group (size 1, or 2-3 with
  `group_prob`) appears at a portal's spawn point and picks another portal to leave by.
- Route of a group's leader: own mouth -> optional via point on the walkable floor ->
  optional stop (a favoured spot or a random floor point, `stop_s` seconds) -> target mouth
  -> target spawn point, where the group disappears (exit).
- Motion: a social-force model at 10 Hz (goal attraction with relaxation time 0.5 s,
  exponential repulsion from other people and from walls/obstacles), with a hard constraint
  that keeps body centres 0.15 m off walls, a sticky side for passing an obstacle in the way,
  and a deadlock breaker (no headway for 4 s: a detour via a free point nearby). Between the
  10 Hz decisions people move at constant velocity, evaluated exactly at the scan times.
- Groups: members come through the portal one behind the other (out through its mouth) and
  then keep a slot beside their leader (abreast, ~0.7 m apart), the other side or behind it
  when a wall is in the way, and stand beside them while the leader stops; they leave with
  the leader.
- Gait: each person has two leg circles (radius 0.06-0.08 m). One leg stands still while the
  other swings from behind to `step/2` ahead of the body (smoothstep in the distance walked),
  then they swap: legs alternate and the standing leg stays put. Step length grows with speed
  (~0.65 m at 1.3 m/s); in sharp turns the far foot steps early, so feet stay < ~0.9 m apart. When a person stops, the feet settle beside each other; standing
  people shift their weight now and then (one foot moves a few cm, about every 6 s).
- Truth state: `walk`/`stop` from the body speed with hysteresis: walk as soon as the speed
  exceeds 0.35 m/s; stop once it stays below 0.2 m/s for 0.3 s (or drops below 0.1 m/s), so
  slowing or jostled people do not flicker. Heading is the walking direction, kept while
  stopped.

`advance(t)` returns the truth events (enter, exit, walk, stop) it produced; `snapshot()`
gives the rows of the truth tracks; `leg_circles()` the circles the sensors see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import box_segments, crosses_segments, nearest_on_segments, point_in_polygon
from .scenario import Scenario

_STOP_BELOW = 0.2
_WALK_ABOVE = 0.35
_TAU = 0.5  # s, relaxation towards the desired velocity
_BODY_R = 0.25  # m, personal radius for avoidance
_HIP = 0.10  # m, half the lateral distance between the legs
_DYN_DT = 0.1  # s, period of decisions and forces
_CLEAR = 0.15  # m, closest a body centre comes to a wall
_PERSIST = 0.3  # s, a motion state change must hold this long


@dataclass
class TruthEvent:
    t_s: float  # true time (reference clock) in seconds since start
    track_id: int
    event: str  # enter | exit | walk | stop
    x: float
    y: float
    angle: float
    portal: str = ""


def _step_length(speed):
    """Step length (m) grows with walking speed: ~0.65 m at 1.3 m/s."""
    return np.clip(0.3 + 0.27 * np.asarray(speed, dtype=np.float64), 0.3, 0.75)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class Crowd:
    """Everyone present in the scene, advanced in time by `advance(t_s)`."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator, start_s: float = 0.0) -> None:
        self.sc = scenario
        self.rng = rng
        self.t = start_s
        self.next_id = 1
        # People avoid walls, obstacles and the sensors' housings (not seen by the lasers,
        # which sit inside them).
        housings = [box_segments(sp.x - 0.12, sp.y - 0.12, sp.x + 0.12, sp.y + 0.12) for sp in scenario.sensors]
        self.obstacles = np.vstack([scenario.world.obstacle_segments(), *housings])
        self.n = 0
        cap = 16
        self._alloc(cap)
        self.routes: list[list[tuple[float, float, float]]] = []  # per slot: (x, y, dwell_s)
        self.exit_portal: list[str] = []
        rate = scenario.arrivals_per_min / 60.0
        self.rate = rate
        self.next_arrival = start_s + (rng.exponential(1.0 / rate) if rate > 0 else math.inf)
        self.next_dyn = start_s
        self.queue: list[tuple] = []  # group members waiting to come through the portal
        self._weights = np.array([p.weight for p in scenario.portals], dtype=np.float64)

    # ----------------------------------------------------------------- storage
    def _alloc(self, cap: int) -> None:
        def grow(name: str, shape: tuple[int, ...], dtype=np.float64, fill=0.0) -> None:
            new = np.full((cap, *shape), fill, dtype=dtype)
            old = getattr(self, name, None)
            if old is not None:
                new[: self.n] = old[: self.n]
            setattr(self, name, new)

        grow("pid", (), np.int64, 0)
        grow("pos", (2,))
        grow("vel", (2,))
        grow("heading", ())
        grow("v_pref", ())
        grow("goal", (2,))
        grow("dwell_until", (), fill=-math.inf)
        grow("goal_since", ())  # when the current waypoint became the goal (s)
        grow("leader", (), np.int64, -1)  # pid of the leader, -1 = leads itself
        grow("slot", ())  # lateral offset beside the leader (m)
        grow("feet", (2, 2))
        grow("swing_from", (2,))
        grow("stance", (), np.int64, 0)
        grow("step_dist", ())
        grow("step_len", (), fill=0.5)  # length of the current step, fixed at lift-off
        grow("stance_reach", ())  # how far ahead of the body the standing foot landed
        grow("leg_r", ())
        grow("stopped", (), bool, False)
        grow("pending", ())
        grow("fidget", (2, 2))
        grow("pass_side", (), fill=1.0)
        grow("slow_since", ())  # since when a walker has made no headway (s)
        grow("best_dist", (), fill=math.inf)  # closest to the current goal since then (m)
        grow("entry", (2,))  # followers: the mouth of the portal they came through
        grow("has_entry", (), bool, False)  # +1 / -1: which way round an obstacle in the way  # standing: where each foot rests relative to its neutral place  # how long the other motion state has been holding (s)
        self.cap = cap

    def _add(self, pos, heading, v_pref, leader_pid, slot, route, exit_portal) -> int:
        if self.n == self.cap:
            self._alloc(self.cap * 2)
        i = self.n
        self.n += 1
        pid = self.next_id
        self.next_id += 1
        self.pid[i] = pid
        self.pos[i] = pos
        self.heading[i] = heading
        self.vel[i] = v_pref * np.array([math.cos(heading), math.sin(heading)])
        self.v_pref[i] = v_pref
        self.dwell_until[i] = -math.inf
        self.goal_since[i] = self.t
        self.leader[i] = leader_pid
        self.slot[i] = slot
        h = np.array([math.cos(heading), math.sin(heading)])
        lat = np.array([-h[1], h[0]])
        # Start mid-stride: left leg planted a little ahead, right leg swinging from behind.
        self.feet[i, 0] = pos + lat * _HIP + h * 0.15
        self.feet[i, 1] = pos - lat * _HIP - h * 0.15
        self.swing_from[i] = self.feet[i, 1]
        self.stance[i] = 0
        self.step_dist[i] = 0.0
        self.step_len[i] = _step_length(v_pref)
        self.stance_reach[i] = 0.15
        self.leg_r[i] = self.rng.uniform(0.06, 0.08)
        self.stopped[i] = False
        self.pending[i] = 0.0
        self.fidget[i] = 0.0
        self.pass_side[i] = 1.0 if self.rng.random() < 0.5 else -1.0
        self.slow_since[i] = self.t
        self.best_dist[i] = math.inf
        self.has_entry[i] = False
        self.routes.append(list(route))
        self.exit_portal.append(exit_portal)
        self.goal[i] = route[0][:2] if route else pos
        return i

    def _remove(self, keep: np.ndarray) -> None:
        idx = np.flatnonzero(keep)
        for name in ("pid", "pos", "vel", "heading", "v_pref", "goal", "dwell_until", "goal_since", "leader", "slot",
                     "feet", "swing_from", "stance", "step_dist", "step_len", "stance_reach", "leg_r", "stopped", "pending", "fidget", "pass_side", "slow_since", "best_dist", "entry", "has_entry"):
            arr = getattr(self, name)
            arr[: len(idx)] = arr[idx]
        self.routes = [self.routes[i] for i in idx]
        self.exit_portal = [self.exit_portal[i] for i in idx]
        self.n = len(idx)

    # ----------------------------------------------------------------- arrivals
    def _random_floor_point(self) -> tuple[float, float]:
        rects = self.sc.world.walkable
        if not rects:
            return (0.0, 0.0)
        areas = np.array([(x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in rects])
        x0, y0, x1, y1 = rects[self.rng.choice(len(rects), p=areas / areas.sum())]
        return (float(self.rng.uniform(x0, x1)), float(self.rng.uniform(y0, y1)))

    def _spawn_group(self, t: float, events: list[TruthEvent]) -> None:
        sc = self.sc
        rng = self.rng
        if len(sc.portals) < 2:
            return
        w = self._weights / self._weights.sum()
        a = int(rng.choice(len(sc.portals), p=w))
        w2 = w.copy()
        w2[a] = 0.0
        b = int(rng.choice(len(sc.portals), p=w2 / w2.sum()))
        pa, pb = sc.portals[a], sc.portals[b]
        size = 1
        if rng.random() < sc.group_prob:
            size = 2 if rng.random() < 0.7 else 3
        route: list[tuple[float, float, float]] = [(*pa.mouth, 0.0)]
        if rng.random() < sc.via_prob and sc.world.walkable:
            route.append((*self._random_floor_point(), 0.0))
        if rng.random() < sc.stop_prob:
            if sc.stop_spots and rng.random() < 0.5:
                spot = np.asarray(sc.stop_spots[int(rng.integers(len(sc.stop_spots)))]) + rng.normal(0.0, 0.3, 2)
            else:
                spot = self._random_floor_point()
            route.append((float(spot[0]), float(spot[1]), float(rng.uniform(*sc.stop_s))))
        route.append((*pb.mouth, 0.0))
        route.append((*pb.spawn, 0.0))
        v = float(rng.uniform(*sc.walk_speed))
        start = np.array(pa.spawn, dtype=np.float64)
        d = np.array(route[0][:2]) - start
        heading = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-6 else 0.0
        slots = {1: [0.0], 2: [0.35, -0.35], 3: [0.0, 0.7, -0.7]}[size]
        leader_pid = -1
        for k, off in enumerate(slots):
            if k == 0:
                pos = start + rng.normal(0.0, 0.03, 2)
                i = self._add(pos, heading, v, -1, 0.0, route, pb.name)
                leader_pid = int(self.pid[i])
                events.append(TruthEvent(t, leader_pid, "enter", float(pos[0]), float(pos[1]), heading, pa.name))
                events.append(TruthEvent(t, leader_pid, "walk", float(pos[0]), float(pos[1]), heading))
            else:
                # Members come through the portal one behind the other (a door is narrow) and
                # fan out to their places beside the leader (offset stored relative to it).
                self.queue.append((t + 0.5 * k / v, start, heading, v, leader_pid, off - slots[0], pb.name, pa.name))

    def _spawn_queued(self, t: float, events: list[TruthEvent]) -> None:
        due = [q for q in self.queue if q[0] <= t + 1e-9]
        if not due:
            return
        self.queue = [q for q in self.queue if q[0] > t + 1e-9]
        alive = set(int(p) for p in self.pid[: self.n])
        for _, start, heading, v, leader_pid, off, exit_name, portal in due:
            pos = np.asarray(start) + self.rng.normal(0.0, 0.03, 2)
            i = self._add(pos, heading, v, leader_pid if leader_pid in alive else -1, off, [], exit_name)
            if leader_pid not in alive:
                p = next(p for p in self.sc.portals if p.name == exit_name)
                self.routes[i] = [(*p.mouth, 0.0), (*p.spawn, 0.0)]
                self.goal[i] = p.mouth
            else:
                # Out of the portal the way the leader went (its mouth) before joining them.
                self.entry[i] = next(p for p in self.sc.portals if p.name == portal).mouth
                self.has_entry[i] = True
            pid = int(self.pid[i])
            events.append(TruthEvent(t, pid, "enter", float(pos[0]), float(pos[1]), heading, portal))
            events.append(TruthEvent(t, pid, "walk", float(pos[0]), float(pos[1]), heading))

    # ----------------------------------------------------------------- dynamics
    def advance(self, t: float) -> list[TruthEvent]:
        """Move everyone to time t (s); returns the truth events that happened on the way.

        Decisions and forces (routes, avoidance, groups, events) run at a fixed 10 Hz;
        between them everyone moves at constant velocity and the legs swing, exactly at
        the requested times (the scan times), which keeps the cost per scan small."""
        events: list[TruthEvent] = []
        while True:
            if self.t >= self.next_dyn - 1e-9:
                while self.next_arrival <= self.t + 1e-9:
                    self._spawn_group(self.t, events)
                    self.next_arrival += self.rng.exponential(1.0 / self.rate)
                self._spawn_queued(self.t, events)
                self._step(_DYN_DT, self.t, events)
                self.next_dyn += _DYN_DT
            if self.t >= t - 1e-12:
                break
            t_next = min(t, self.next_dyn)
            self._move(t_next - self.t)
            self.t = t_next
        return events

    def _move(self, dt: float) -> None:
        n = self.n
        if n == 0 or dt <= 0:
            return
        vel = self.vel[:n]
        self.pos[:n] += vel * dt
        sp = np.hypot(vel[:, 0], vel[:, 1])
        moving = sp > 0.15
        new_h = np.arctan2(vel[:, 1], vel[:, 0])
        # Smooth the heading a little so the gait does not wobble with small velocity noise.
        dh = np.remainder(new_h - self.heading[:n] + np.pi, 2 * np.pi) - np.pi
        h = self.heading[:n] + dh * min(1.0, dt / 0.15)
        self.heading[:n] = np.where(moving, np.remainder(h + np.pi, 2 * np.pi) - np.pi, self.heading[:n])
        self._gait(dt, sp)

    def _detour(self, pos: np.ndarray, goal: np.ndarray) -> tuple[float, float] | None:
        """A free point ~1 m away, sideways or back from the goal direction, reachable in a
        straight line and on the floor (when the world describes it)."""
        d = goal - pos
        base = math.atan2(d[1], d[0])
        world = self.sc.world
        for _ in range(8):
            a = base + self.rng.choice([-1.0, 1.0]) * self.rng.uniform(math.pi / 3, math.pi)
            q = pos + self.rng.uniform(0.8, 1.5) * np.array([math.cos(a), math.sin(a)])
            if crosses_segments(pos[None, :], q[None, :], self.obstacles)[0]:
                continue
            if world.floor and not world.on_floor(q[0], q[1])[0]:
                continue
            near = nearest_on_segments(q[None, :], self.obstacles)[0]
            if len(near) and np.min(np.hypot(*(q - near).T)) < 0.35:
                continue
            return (float(q[0]), float(q[1]))
        return None

    def _slot_free(self, lead_pos: np.ndarray, target: np.ndarray) -> np.ndarray:
        """A slot is free when the leader sees it (no wall between) and it is off the walls."""
        ok = ~crosses_segments(lead_pos, target, self.sc.world.segments)
        if len(self.obstacles):
            near = nearest_on_segments(target, self.obstacles)
            ok &= np.min(np.hypot(*(target[:, None, :] - near).transpose(2, 0, 1)), axis=1) >= 0.35
        return ok

    def _slot_targets(self, lead_pos: np.ndarray, lead_heading: np.ndarray, slot: np.ndarray) -> np.ndarray:
        """Where each follower walks: beside the leader; the other side when that side is
        against a wall; behind the leader when both are (a doorway, a corridor). Decided from
        the leader's pose alone, so a follower does not dither between choices."""
        lat = np.column_stack([-np.sin(lead_heading), np.cos(lead_heading)])
        fwd = np.column_stack([np.cos(lead_heading), np.sin(lead_heading)])
        target = lead_pos + lat * slot[:, None]
        free = self._slot_free(lead_pos, target)
        if not free.all():
            other = lead_pos + lat * -slot[:, None]
            use_other = ~free & self._slot_free(lead_pos, other)
            target[use_other] = other[use_other]
            behind = ~free & ~use_other
            target[behind] = lead_pos[behind] - fwd[behind] * 0.6
        return target

    def _leader_index(self) -> np.ndarray:
        """Row of each person's leader (-1: leads itself, or the leader has gone). Rows stay
        in ascending id order (appended in order, removal keeps order): a binary search."""
        n = self.n
        pid = self.pid[:n]
        leader = self.leader[:n]
        j = np.minimum(np.searchsorted(pid, leader), n - 1)
        return np.where((leader >= 0) & (pid[j] == leader), j, -1)

    def _step(self, dt: float, t: float, events: list[TruthEvent]) -> None:
        n = self.n
        if n == 0:
            return
        pos = self.pos[:n]
        vel = self.vel[:n]
        pid = self.pid[:n]
        leader = self.leader[:n]
        dwelling = self.dwell_until[:n] > t
        lead_idx = self._leader_index()

        # Leaders: follow the route; drop followers whose leader has gone (they go alone).
        finished = np.zeros(n, dtype=bool)
        for i in np.flatnonzero((leader >= 0) & (lead_idx < 0)):
            self.leader[i] = -1
            exit_pt = self.routes[i][-1] if self.routes[i] else None
            if exit_pt is None:
                # Walk to the leader's exit: the nearest portal spawn named like ours.
                p = next(p for p in self.sc.portals if p.name == self.exit_portal[i])
                self.routes[i] = [(*p.spawn, 0.0)]
            self.goal[i] = self.routes[i][0][:2]
            self.goal_since[i] = t
            self.best_dist[i] = math.inf
        leader = self.leader[:n]
        lead_idx = self._leader_index()
        solo = lead_idx < 0
        to_goal = self.goal[:n] - pos
        dist = np.hypot(to_goal[:, 0], to_goal[:, 1])
        # Deadlock breaker: someone who has made no headway for 4 s (jammed in a corner or a
        # crowd) takes a detour via a nearby free point.
        # Headway = getting 0.3 m closer to the current goal.
        better = dist < self.best_dist[:n] - 0.3
        self.best_dist[:n] = np.where(better, dist, self.best_dist[:n])
        moving_on = dwelling | better | (dist < 1.0) | ~solo
        self.slow_since[:n] = np.where(moving_on, t, self.slow_since[:n])
        for i in np.flatnonzero(t - self.slow_since[:n] > 4.0):
            self.slow_since[i] = t
            self.best_dist[i] = np.inf
            self.pass_side[i] = -self.pass_side[i]  # the other way round, too
            detour = self._detour(pos[i], self.goal[i])
            if detour is not None and self.routes[i]:
                self.routes[i].insert(0, (*detour, 0.0))
                self.goal[i] = detour
                self.goal_since[i] = t
                self.best_dist[i] = math.inf
                dist[i] = float(np.hypot(*(self.goal[i] - pos[i])))
        for i in np.flatnonzero(solo & ~dwelling):
            route = self.routes[i]
            if not route:
                finished[i] = True
                continue
            gx, gy, dwell = route[0]
            tol = 0.3 if dwell > 0 else (0.35 if len(route) == 1 else 0.8)
            waited = t - self.goal_since[i]
            # Someone may already stand on the spot, or a crowd may block a waypoint: settle
            # nearby after a while instead of circling around it forever.
            if dwell > 0 and waited > 5.0 + dist[i]:
                tol = 1.0
            elif waited > 60.0:
                tol = math.inf
            if dist[i] < tol:
                route.pop(0)
                if dwell > 0:
                    self.dwell_until[i] = t + dwell
                    dwelling[i] = True
                if not route:
                    finished[i] = True
                else:
                    self.goal[i] = route[0][:2]
                    self.goal_since[i] = t
                    self.best_dist[i] = math.inf
        to_goal = self.goal[:n] - pos
        dist = np.maximum(np.hypot(to_goal[:, 0], to_goal[:, 1]), 1e-6)
        # Slow down towards a stop point or the exit, walk at the preferred speed otherwise.
        next_dwell = np.array([r[0][2] > 0 or len(r) == 1 if r else True for r in self.routes[:n]])
        speed = np.where(next_dwell, np.minimum(self.v_pref[:n], 0.3 + dist * 0.8), self.v_pref[:n])
        v_des = to_goal / dist[:, None] * speed[:, None]
        v_des[dwelling] = 0.0

        # Followers: a slot beside the leader, perpendicular to the leader's heading.
        fol = np.flatnonzero(~solo)
        if len(fol):
            li = lead_idx[fol]
            lh = self.heading[:n][li]
            target = self._slot_targets(pos[li], lh, self.slot[:n][fol])
            gain = 2.0
            v_des[fol] = vel[li] + gain * (target - pos[fol])
            # Still inside the portal with a wall between follower and slot (a doorway):
            # first walk out through the mouth, as the leader did.
            ent = self.has_entry[:n][fol]
            if ent.any():
                reached = np.hypot(*(self.entry[:n][fol] - pos[fol]).T) < 0.6
                walled = crosses_segments(pos[fol], target, self.sc.world.segments)
                self.has_entry[fol[ent & reached]] = False
                go = fol[ent & walled & ~reached]
                if len(go):
                    d = self.entry[go] - pos[go]
                    v_des[go] = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-6)[:, None] * self.v_pref[go, None]
            sp = np.hypot(v_des[fol, 0], v_des[fol, 1])
            cap = np.maximum(self.v_pref[:n][fol] * 1.3, 0.3)
            v_des[fol] *= np.minimum(1.0, cap / np.maximum(sp, 1e-6))[:, None]
            lead_dwell = dwelling[li]
            close = np.hypot(*(target - pos[fol]).T) < 0.15
            v_des[fol[lead_dwell & close]] = 0.0
            dwelling[fol[lead_dwell]] |= close[lead_dwell]

        force = np.zeros((n, 2))
        if n > 1:
            # A tiny per-person offset: two people on one spot still push apart.
            jit = 1e-3 * np.column_stack([np.cos(pid * 2.39996), np.sin(pid * 2.39996)])
            diff = (pos + jit)[:, None, :] - (pos + jit)[None, :, :]
            d = np.hypot(diff[..., 0], diff[..., 1])
            np.fill_diagonal(d, np.inf)
            same_group = (np.where(solo, pid, leader)[:, None] == np.where(solo, pid, leader)[None, :])
            strength = np.where(same_group, 0.3, 2.0)
            mag = strength * np.exp((2 * _BODY_R - d) / 0.3) * (d < 3.0)
            force += np.sum(mag[..., None] * diff / np.maximum(d, 1e-6)[..., None], axis=1)
        if len(self.obstacles):
            near = nearest_on_segments(pos, self.obstacles)
            away = pos[:, None, :] - near
            dw = np.maximum(np.hypot(away[..., 0], away[..., 1]), 1e-6)
            mag = 3.0 * np.exp((_BODY_R - dw) / 0.12) * (dw < 1.5)
            nrm = away / dw[..., None]
            force += np.sum(mag[..., None] * nrm, axis=1)
            # Slide around an obstacle instead of stalling in front of it: push along the
            # obstacle's surface, towards the side the desired direction leans to.
            # Only the nearest obstacle steers (several faces of one pillar would cancel out);
            # head-on, each person has a side they prefer to pass on.
            rows = np.arange(n)
            k = np.argmin(dw, axis=1)
            nk = nrm[rows, k]
            vd = v_des / np.maximum(np.hypot(v_des[:, 0], v_des[:, 1]), 1e-6)[:, None]
            into = -np.sum(nk * vd, axis=1)  # > 0: heading into the obstacle
            # ... and only when it stands in the way (not a door jamb beside the path).
            ahead = pos + vd * np.minimum(dist, 2.0)[:, None]
            into = np.where(crosses_segments(pos, ahead, self.obstacles[k], pairwise=True), into, 0.0)
            perp = np.column_stack([-nk[:, 1], nk[:, 0]])
            lean = np.sum(perp * vd, axis=1)
            # The side sticks (a person does not dither in front of a pillar): set by the goal's
            # side when that is clear, else kept (initially by the person's own preference).
            self.pass_side[:n] = np.where(np.abs(lean) > 0.3, np.sign(lean), self.pass_side[:n])
            force += (mag[rows, k] * np.clip(into, 0.0, 1.0) * 2.0 * self.pass_side[:n])[:, None] * perp
        force[dwelling] *= 0.2  # standing people barely yield
        acc = (v_des - vel) / _TAU + force
        vel = vel + acc * dt
        sp = np.hypot(vel[:, 0], vel[:, 1])
        vmax = np.maximum(self.v_pref[:n] * 1.4, 0.5)
        vel *= np.minimum(1.0, vmax / np.maximum(sp, 1e-9))[:, None]
        vel[dwelling & (np.hypot(v_des[:, 0], v_des[:, 1]) == 0)] *= math.exp(-dt / 0.15)
        if len(self.obstacles):
            # Hard constraint: nobody gets closer than _CLEAR to a wall within the next step,
            # however hard the crowd pushes (the approach component is removed: they slide).
            approach = -np.sum(vel[:, None, :] * nrm, axis=2)
            allowed = np.maximum(0.0, (dw - _CLEAR) / dt)
            excess = np.where(dw < 1.0, np.maximum(0.0, approach - allowed), 0.0)
            vel = vel + np.sum(excess[..., None] * nrm, axis=1)
        self.vel[:n] = vel
        sp = np.hypot(vel[:, 0], vel[:, 1])

        # Truth motion state with hysteresis.
        st = self.stopped[:n]
        # Hysteresis in speed plus a short persistence, so a jostled person does not flicker.
        want = np.where(st, sp <= _WALK_ABOVE, sp < _STOP_BELOW)
        self.pending[:n] = np.where(want != st, self.pending[:n] + dt, 0.0)
        # Setting off counts at once (standing people do not jostle past 0.35 m/s); a clear
        # halt too.
        clear = np.where(st, sp > _WALK_ABOVE, sp < _STOP_BELOW / 2)
        change = (self.pending[:n] >= _PERSIST - 1e-9) | clear
        to_stop = change & ~st
        to_walk = change & st
        self.pending[:n][change] = 0.0
        for i in np.flatnonzero(to_stop | to_walk):
            self.stopped[i] = bool(to_stop[i])
            events.append(TruthEvent(t, int(pid[i]), "stop" if to_stop[i] else "walk",
                                     float(self.pos[i, 0]), float(self.pos[i, 1]), float(self.heading[i])))

        # Weight shifts of standing people: about one every 6 s, one foot, a few cm.
        standing = np.flatnonzero(sp < 0.15)
        if len(standing):
            shift = standing[self.rng.random(len(standing)) < dt / 6.0]
            for i in shift:
                self.fidget[i, int(self.rng.integers(2))] = np.clip(self.rng.normal(0.0, 0.06, 2), -0.15, 0.15)
        self.fidget[:n][sp > 0.3] = 0.0

        # Groups leave together: followers exit with their leader when they are near.
        if finished.any():
            for i in np.flatnonzero(finished):
                events.append(TruthEvent(t, int(pid[i]), "exit", float(self.pos[i, 0]), float(self.pos[i, 1]),
                                         float(self.heading[i]), self.exit_portal[i]))
            gone = set(int(p) for p in pid[finished])
            for i in np.flatnonzero(~finished & ~solo):
                if int(leader[i]) in gone:
                    # Leave with the leader when in the same portal, else walk there alone.
                    portal = next(p for p in self.sc.portals if p.name == self.exit_portal[i])
                    if point_in_polygon(self.pos[i, 0], self.pos[i, 1], portal.polygon)[0]:
                        finished[i] = True
                        events.append(TruthEvent(t, int(pid[i]), "exit", float(self.pos[i, 0]), float(self.pos[i, 1]),
                                                 float(self.heading[i]), self.exit_portal[i]))
            self._remove(~finished)

    def _gait(self, dt: float, sp: np.ndarray) -> None:
        n = self.n
        h = self.heading[:n]
        c, sn = np.cos(h), np.sin(h)
        # The length is fixed when the foot lifts off, so a person starting to walk takes a
        # short first step and the feet never end up more than about a step apart.
        step = self.step_len[:n]
        slow = sp < 0.15
        # Walking: progress by distance; slow/standing: finish the step in ~0.4 s, feet together.
        self.step_dist[:n] += np.where(slow, step * dt / 0.4, sp * dt)
        swing = 1 - self.stance[:n]
        side = np.where(swing == 0, _HIP, -_HIP)  # leg 0 is the left leg
        reach = np.where(slow, 0.0, step / 2)
        target = np.empty((n, 2))
        target[:, 0] = self.pos[:n, 0] + c * reach - sn * side
        target[:, 1] = self.pos[:n, 1] + sn * reach + c * side
        if slow.any():
            # Standing people shift their weight now and then: a foot moves a few cm.
            target[slow] += self.fidget[:n][slow, swing[slow]]
        # A step ends when the body has passed the standing foot by as much as that foot was
        # ahead when it landed plus half the new step: the feet stay about a step apart even
        # when the speed (and so the step length) changes.
        travel = np.maximum(self.stance_reach[:n] + reach, 0.1)
        phase = self.step_dist[:n] / np.where(slow, step, travel)
        s = _smoothstep(phase)[:, None]
        rows = np.arange(n)
        self.feet[rows, swing] = self.swing_from[:n] + s * (target - self.swing_from[:n])
        # In sharp turns the body can leave the standing foot behind: then the swinging foot
        # comes down where it is and the far one steps (nobody straddles more than ~0.9 m).
        stance_pos = self.feet[rows, self.stance[:n]]
        far = (np.hypot(*(stance_pos - self.pos[:n]).T) > 0.5) & (phase > 0.3) & (phase < 1.0)
        done = phase >= 1.0
        if far.any():
            self.stance_reach[:n][far] = np.clip(
                np.sum((self.feet[rows, swing] - self.pos[:n])[far] * np.column_stack([c, sn])[far], axis=1), 0.0, 0.4)
            target[far] = self.feet[rows[far], swing[far]]
        landed = np.flatnonzero(done | far)
        if len(landed):
            self.feet[landed, swing[landed]] = target[landed]
            old_stance = self.stance[landed]
            self.stance[landed] = 1 - old_stance
            self.swing_from[landed] = self.feet[landed, old_stance]
            self.step_dist[landed] = 0.0
            self.step_len[landed] = _step_length(sp[landed])
            normal = np.flatnonzero(done[landed])
            self.stance_reach[landed[normal]] = reach[landed[normal]]

    # ----------------------------------------------------------------- views
    def leg_circles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centres (2n, 2), radii (2n,), owner pid (2n,)) of every leg present."""
        n = self.n
        return (self.feet[:n].reshape(-1, 2).copy(), np.repeat(self.leg_r[:n], 2),
                np.repeat(self.pid[:n], 2))

    def snapshot(self) -> dict[str, np.ndarray]:
        """Truth of everyone present now: pid, x, y, vx, vy, heading, stopped, legs (n, 2, 2)."""
        n = self.n
        return {
            "pid": self.pid[:n].copy(),
            "x": self.pos[:n, 0].copy(),
            "y": self.pos[:n, 1].copy(),
            "vx": self.vel[:n, 0].copy(),
            "vy": self.vel[:n, 1].copy(),
            "heading": self.heading[:n].copy(),
            "stopped": self.stopped[:n].copy(),
            "legs": self.feet[:n].copy(),
        }
