"""Multi-person tracker (pure): Hungarian assignment, constant-velocity Kalman filters.

Per fused frame (`Tracker.step(t_ns, people)`):

1. Predict every track to the frame time (constant velocity; while a track coasts
   unseen its velocity decays with `coast_decay_s`, because people who vanish behind
   others mostly keep walking but the longer they are gone the less we know).
2. Group separation: the frame's legs are regrouped with the predictions of the tracks
   as priors (people.group_legs): each recently seen track takes at most two legs near
   its prediction, so two people walking side by side stay two detections.
3. Assignment in two stages with scipy's linear_sum_assignment: first the recently
   seen tracks (distance gate `gate_m`), then the coasting ones against what is left,
   with a gate that grows with the time unseen (`gate_growth_mps`, up to `max_gate_m`).
   That second stage is the gap closing: a person hidden for a second or two who
   reappears near the prediction keeps the id.
4. Births from unassigned detections (not on top of an existing track), confirmation
   after `confirm_hits` hits and `confirm_age_s` of life, deletion of tentative tracks
   unseen for `tentative_unseen_s` and of confirmed ones unseen for `delete_unseen_s`;
   duplicate tracks on one person are merged (the younger goes).
5. Motion state with hysteresis: `stop` while the speed (least-squares slope of the
   detections over the last `speed_window_s`, robust to the gait's sway) stays below
   `stop_speed` for `state_hold_s`, `walk` once it is above `walk_speed` as long.
6. Heading: the direction of motion while walking; while standing, the normal of the
   line through the two legs (the paper's two-legged pose), the one of the two normals
   closer to the previous heading; smoothed on the circle.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .people import ClusterParams, Leg, Person, group_legs

BIG = 1e6


@dataclass(frozen=True)
class TrackerParams:
    gate_m: float = 0.7
    gate_growth_mps: float = 1.0
    max_gate_m: float = 1.8
    recent_s: float = 0.25  # tracks seen this recently take part in the first stage
    confirm_hits: int = 3
    confirm_age_s: float = 0.1
    tentative_unseen_s: float = 0.3
    delete_unseen_s: float = 2.5
    report_unseen_s: float = 0.1  # confirmed tracks unseen longer are not reported (still kept for gap closing)
    coast_decay_s: float = 2.0
    birth_min_score: float = 0.3
    birth_clearance_m: float = 1.00  # no birth of a one-leg detection this close to a track
    birth_clearance_pair_m: float = 0.50  # ... of a two-leg detection
    merge_m: float = 0.35  # two tracks this close for merge_s are one person
    merge_s: float = 0.8
    merge_legs_m: float = 0.6  # ... or this close while each is seen with one leg only
    q_accel: float = 1.5  # white-acceleration process noise, m^2/s^3
    r_meas_m: float = 0.08
    init_speed_std: float = 1.0
    stop_speed: float = 0.20
    walk_speed: float = 0.35
    state_hold_s: float = 0.3
    speed_window_s: float = 0.8
    heading_smooth: float = 0.3  # weight of a new heading measurement
    regroup: bool = True
    absent_report_s: float = 0.15  # a track unseen where the sensors see through is not reported after this
    absent_delete_s: float = 0.6  # ... and deleted after this


@dataclass(slots=True)
class TrackOut:
    """What the tracker reports of one track in one frame."""

    id: int
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    state: str
    coasting: bool
    age: int
    hits: int
    legs: list[tuple[float, float]]
    first_ns: int
    first_x: float
    first_y: float
    last_ns: int
    last_x: float
    last_y: float


class _SpeedWindow:
    """A track's detections of the last `window_s` seconds and their least-squares speed.

    The regression's sums are kept up to date as detections come and go (relative to an
    origin near them, re-based now and then so float64 keeps the precision), so a frame
    costs a few operations per track instead of a pass over the window.
    """

    __slots__ = ("window_s", "pts", "origin", "sums", "adds")
    REBASE_EVERY = 256

    def __init__(self, window_s: float):
        self.window_s = window_s
        self.pts: deque[tuple[float, float, float]] = deque()
        self.origin = (0.0, 0.0, 0.0)
        self.sums = [0.0] * 6  # st, sx, sy, stt, stx, sty
        self.adds = 0

    def add(self, t: float, x: float, y: float) -> None:
        pts = self.pts
        pts.append((t, x, y))
        lo = t - self.window_s
        t0, x0, y0 = self.origin
        s = self.sums
        while pts[0][0] < lo:  # inline, not a method per term: this runs per detection of every track
            ot, ox, oy = pts.popleft()
            d, u, v = ot - t0, ox - x0, oy - y0
            s[0] -= d
            s[1] -= u
            s[2] -= v
            s[3] -= d * d
            s[4] -= d * u
            s[5] -= d * v
        self.adds += 1
        if self.adds >= self.REBASE_EVERY or len(pts) == 1:
            # re-based on the newest detection: the sums again from the window's detections
            self.adds = 0
            self.origin = pts[-1]
            self.sums = [0.0] * 6
            for e in pts:
                self._add(*e)
        else:
            self._add(t, x, y)

    def _add(self, t: float, x: float, y: float) -> None:
        t0, x0, y0 = self.origin
        d, u, v = t - t0, x - x0, y - y0
        s = self.sums
        s[0] += d
        s[1] += u
        s[2] += v
        s[3] += d * d
        s[4] += d * u
        s[5] += d * v

    def speed(self) -> float | None:
        """None while the window holds too little (under 3 detections or a quarter of its span)."""
        pts = self.pts
        m = len(pts)
        if m < 3 or pts[-1][0] - pts[0][0] < 0.25 * self.window_s:
            return None
        st, sx, sy, stt, stx, sty = self.sums
        den = m * stt - st * st
        if den <= 0:
            return 0.0
        return math.hypot(m * stx - st * sx, m * sty - st * sy) / den


@dataclass(slots=True)
class _Track:
    id: int
    x: list[float]  # [px, py, vx, vy]
    P: tuple[float, float, float]  # per-axis covariance: pos var, pos-vel cov, vel var
    first_t: float
    first_xy: tuple[float, float]
    last_t: float
    last_xy: tuple[float, float]
    hits: int = 1
    frames: int = 1
    confirmed: bool = False
    state: str = "stop"
    state_since: float = 0.0  # when the speed last crossed to the other side of the hysteresis
    heading: float = 0.0
    heading_known: bool = False
    legs: list[tuple[float, float]] = field(default_factory=list)
    window: _SpeedWindow | None = None  # the detections of the last speed_window_s
    near_since: float | None = None  # merge bookkeeping
    seen_now: bool = False
    absent: float = 0.0  # time unseen while its place was in plain view (not occluded)
    first_ns: int | None = None  # first_t on the frames' clock, once reported

    def unseen(self, t: float) -> float:
        return t - self.last_t


class Tracker:
    def __init__(self, params: TrackerParams | None = None, cluster: ClusterParams | None = None):
        # scipy.optimize takes 0.4 s to import: paid by the processes that track, not by every
        # importer of the tracker's parameters (fusion, the CLI)
        from scipy.optimize import linear_sum_assignment

        self._lsa = linear_sum_assignment
        self.p = params or TrackerParams()
        self.cp = cluster or ClusterParams()
        self.tracks: list[_Track] = []
        self.next_id = 1
        self.t: float | None = None
        self.t0_ns: int | None = None
        self.frame = 0

    # --- time: seconds since the first frame, so float64 keeps microseconds ---
    def _sec(self, t_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = int(t_ns)
        return (int(t_ns) - self.t0_ns) * 1e-9

    def _ns(self, t: float) -> int:
        assert self.t0_ns is not None
        return self.t0_ns + int(round(t * 1e9))

    # The filter's two axes are independent and alike (diagonal start, per-axis process noise,
    # measurement noise r^2 I): one 2x2 covariance (pos var, pos-vel cov, vel var) serves both,
    # and the Kalman step is a few float operations instead of 4x4 numpy products.
    def _predict(self, tr: _Track, dt: float) -> None:
        if dt <= 0:
            return
        p = self.p
        q = p.q_accel
        a, b, c = tr.P
        tr.P = (a + 2 * dt * b + dt * dt * c + q * dt**3 / 3, b + dt * c + q * dt * dt / 2, c + q * dt)
        x = tr.x
        x[0] += dt * x[2]
        x[1] += dt * x[3]
        unseen = self.t - tr.last_t if self.t is not None else 0.0
        if unseen > 0.3 and p.coast_decay_s > 0:
            f = math.exp(-dt / p.coast_decay_s)
            x[2] *= f
            x[3] *= f

    def _update(self, tr: _Track, zx: float, zy: float) -> None:
        a, b, c = tr.P
        s = a + self.p.r_meas_m**2
        k0, k1 = a / s, b / s
        x = tr.x
        ix, iy = zx - x[0], zy - x[1]
        x[0] += k0 * ix
        x[1] += k0 * iy
        x[2] += k1 * ix
        x[3] += k1 * iy
        tr.P = ((1 - k0) * a, (1 - k0) * b, c - k1 * b)

    def _new(self, person: Person, t: float) -> _Track:
        p = self.p
        P = (p.r_meas_m**2, 0.0, p.init_speed_std**2)
        tr = _Track(0, [float(person.x), float(person.y), 0.0, 0.0], P, t, (person.x, person.y), t, (person.x, person.y))
        tr.legs = list(person.legs)
        tr.window = _SpeedWindow(p.speed_window_s)
        tr.window.add(t, person.x, person.y)
        tr.state_since = t
        tr.seen_now = True
        return tr

    def _speed(self, tr: _Track) -> float:
        """Least-squares speed of the detections over the last window (robust to gait sway)."""
        v = tr.window.speed() if tr.window is not None else None
        return float(math.hypot(tr.x[2], tr.x[3])) if v is None else v

    def _motion_state(self, tr: _Track, t: float, first: bool) -> None:
        p = self.p
        v = self._speed(tr)
        if first:
            tr.state = "walk" if v > 0.5 * (p.stop_speed + p.walk_speed) else "stop"
            tr.state_since = t
            return
        if tr.state == "walk":
            crossing = v < p.stop_speed
        else:
            crossing = v > p.walk_speed
        if not crossing:
            tr.state_since = t
        elif t - tr.state_since >= p.state_hold_s:
            tr.state = "stop" if tr.state == "walk" else "walk"
            tr.state_since = t

    def _heading(self, tr: _Track) -> None:
        p = self.p
        vx, vy = tr.x[2], tr.x[3]
        meas = None
        if tr.state == "walk" and math.hypot(vx, vy) > p.stop_speed:
            meas = math.atan2(vy, vx)
        elif len(tr.legs) == 2:
            (ax, ay), (bx, by) = tr.legs
            lx, ly = bx - ax, by - ay
            if math.hypot(lx, ly) > 0.08:
                n1 = math.atan2(lx, -ly)  # one normal of the leg line; the other is n1 + pi
                if tr.heading_known and abs(_wrap(n1 - tr.heading)) > math.pi / 2:
                    n1 = _wrap(n1 + math.pi)
                meas = n1 if tr.heading_known else None  # a lone leg pair says nothing of front/back
        if meas is None:
            return
        if not tr.heading_known:
            tr.heading, tr.heading_known = meas, True
        else:
            a = p.heading_smooth if tr.state == "stop" else max(p.heading_smooth, 0.5)
            tr.heading = _wrap(tr.heading + a * _wrap(meas - tr.heading))

    def _assign(self, tracks: list[_Track], dets: list[Person], det_idx: list[int], gates: list[float], prior_bonus: bool) -> list[tuple[int, int]]:
        if not tracks or not det_idx:
            return []
        # plain Python: a frame has a handful of tracks and detections
        dxy = [(dets[j].x, dets[j].y, dets[j].prior if prior_bonus else -1) for j in det_idx]
        cost = []
        pairs = []  # the (row, column) pairs inside the gate
        for i, tr in enumerate(tracks):
            px, py = tr.x[0], tr.x[1]
            g, tid = gates[i], tr.id
            row = []
            for jj, (x, y, prior) in enumerate(dxy):
                c = math.hypot(px - x, py - y)
                if prior == tid:
                    c *= 0.5
                if c <= g:
                    pairs.append((i, jj))
                else:
                    c = BIG
                row.append(c)
            cost.append(row)
        if not pairs:
            return []
        rows = {i for i, _ in pairs}
        cols = {jj for _, jj in pairs}
        if len(rows) == len(pairs) == len(cols):
            # no two gated pairs share a track or a detection: the optimal assignment takes
            # them all (any other leaves one unmatched, and BIG outweighs every gated cost)
            return [(i, det_idx[jj]) for i, jj in pairs]
        r, k = self._lsa(np.array(cost))
        return [(int(a), det_idx[int(b)]) for a, b in zip(r, k, strict=True) if cost[a][b] < BIG]

    def step(self, t_ns: int, people: list[Person], visible: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[list[TrackOut], list[TrackOut]]:
        """Advance to a frame; returns (reported confirmed tracks, tracks deleted now).

        people: people.Person, or anything with its fields (the tracking service hands over
        the detections as decoded, without copying them into Persons).
        visible: optional test of predicted positions (N, 2) -> (N,) bool, True where the
        sensors see through that place (fusion.visible); a track unseen there is gone, not
        occluded, and stops being reported at once; without it every unseen track coasts.
        """
        p = self.p
        t = self._sec(t_ns)
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        self.frame += 1
        for tr in self.tracks:
            self._predict(tr, dt)
            tr.seen_now = False
        dets = list(people)
        if p.regroup and dets:
            priors = [tr for tr in self.tracks if tr.unseen(t) <= p.recent_s + dt and (tr.confirmed or tr.hits >= 2)]
            legs = [Leg(x, y, 1, d.score, d.sensors) for d in dets for (x, y) in (d.legs or [(d.x, d.y)])]
            if priors and legs:
                dets = group_legs(legs, self.cp, np.array([tr.x[:2] for tr in priors]))
                for d in dets:
                    if d.prior >= 0:
                        d.prior = priors[d.prior].id
        # stage 1: recently seen tracks
        recent = [tr for tr in self.tracks if tr.unseen(t) <= p.recent_s + dt]
        gates = [p.gate_m] * len(recent)
        matches = self._assign(recent, dets, list(range(len(dets))), gates, True)
        used = set()
        for i, j in matches:
            self._hit(recent[i], dets[j], t)
            used.add(j)
        # stage 2: coasting tracks, gap closing with a gate growing with the time unseen
        coasting = [tr for tr in self.tracks if not tr.seen_now]
        left = [j for j in range(len(dets)) if j not in used]
        gates = [min(p.gate_m + p.gate_growth_mps * tr.unseen(t), p.max_gate_m) for tr in coasting]
        for i, j in self._assign(coasting, dets, left, gates, False):
            self._hit(coasting[i], dets[j], t)
            used.add(j)
        # births
        for j, d in enumerate(dets):
            if j in used or d.score < p.birth_min_score:
                continue
            # a lone leg near a track is mostly that person's other leg (or a neighbour's):
            # only a detection with both legs may start a track close to another
            clear = p.birth_clearance_m if len(d.legs) < 2 else p.birth_clearance_pair_m
            if any(math.hypot(tr.x[0] - d.x, tr.x[1] - d.y) < clear for tr in self.tracks):
                continue
            born = self._new(d, t)
            born.id = self.next_id
            self.next_id += 1
            born.frames = 0
            self.tracks.append(born)
        # confirmation, state, heading
        for tr in self.tracks:
            tr.frames += 1
            if tr.frames == 1:
                continue  # born this frame
            if tr.confirmed:
                self._motion_state(tr, t, first=False)
            if tr.seen_now:
                self._heading(tr)
            if not tr.confirmed and tr.hits >= p.confirm_hits and t - tr.first_t >= p.confirm_age_s:
                tr.confirmed = True
                self._motion_state(tr, t, first=True)
                if not tr.heading_known and math.hypot(tr.x[2], tr.x[3]) > 0.1:
                    tr.heading, tr.heading_known = math.atan2(tr.x[3], tr.x[2]), True
        self._merge(t)
        unseen = [tr for tr in self.tracks if not tr.seen_now]
        if visible is not None and unseen:
            vis = visible(np.array([tr.x[:2] for tr in unseen]))
            for tr, v in zip(unseen, vis, strict=True):
                if v:
                    tr.absent += dt
        ended: list[TrackOut] = []
        keep = []
        for tr in self.tracks:
            limit = p.delete_unseen_s if tr.confirmed else p.tentative_unseen_s
            if tr.unseen(t) > limit or tr.absent > p.absent_delete_s:
                if tr.confirmed:
                    ended.append(self._out(tr, t))
                continue
            keep.append(tr)
        self.tracks = keep
        out = [
            self._out(tr, t) for tr in self.tracks
            if tr.confirmed and tr.unseen(t) <= p.report_unseen_s and tr.absent <= p.absent_report_s
        ]
        return out, ended

    def _hit(self, tr: _Track, d: Person, t: float) -> None:
        self._update(tr, float(d.x), float(d.y))
        tr.hits += 1
        tr.last_t = t
        tr.last_xy = (d.x, d.y)
        tr.legs = list(d.legs)
        tr.window.add(t, d.x, d.y)
        tr.seen_now = True
        tr.absent = 0.0

    def _merge(self, t: float) -> None:
        """Two confirmed tracks on one person: keep the older (smaller id), drop the younger."""
        p = self.p
        conf = [tr for tr in self.tracks if tr.confirmed]
        drop = set()
        # a pair farther apart than both merge distances is not close: no distance needed
        far2 = (max(p.merge_m, p.merge_legs_m) * (1 + 1e-9)) ** 2
        pos = [(tr.x[0], tr.x[1]) for tr in conf]
        for a in range(len(conf)):
            ta = conf[a]
            ax, ay = pos[a]
            for b in range(a + 1, len(conf)):
                tb = conf[b]
                young = tb if tb.first_t > ta.first_t else ta
                bx, by = pos[b]
                if (ax - bx) ** 2 + (ay - by) ** 2 > far2:
                    young.near_since = None
                    continue
                d = math.hypot(ax - bx, ay - by)
                # one person split in two: each track lives on one of his legs
                one_each = len(ta.legs) <= 1 and len(tb.legs) <= 1 and ta.seen_now and tb.seen_now
                close = d < p.merge_m or (one_each and d < p.merge_legs_m)
                if close:
                    if young.near_since is None:
                        young.near_since = t
                    elif t - young.near_since >= p.merge_s:
                        drop.add(id(young))
                elif young.near_since is not None:
                    young.near_since = None
        if drop:
            self.tracks = [tr for tr in self.tracks if id(tr) not in drop]

    def _out(self, tr: _Track, t: float) -> TrackOut:
        x = tr.x
        if tr.first_ns is None:
            tr.first_ns = self._ns(tr.first_t)
        # positional: this runs for every reported track of every frame
        return TrackOut(
            tr.id, float(x[0]), float(x[1]), float(x[2]), float(x[3]),
            float(tr.heading if tr.heading_known else math.atan2(x[3], x[2])),
            tr.state, not tr.seen_now, tr.frames, tr.hits, list(tr.legs),
            tr.first_ns, tr.first_xy[0], tr.first_xy[1], self._ns(tr.last_t), tr.last_xy[0], tr.last_xy[1],
        )

    def flush(self) -> list[TrackOut]:
        """End of input: every confirmed track ends (as deleted now)."""
        t = self.t or 0.0
        ended = [self._out(tr, t) for tr in self.tracks if tr.confirmed]
        self.tracks = []
        return ended


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
