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

How it runs: the tracks are rows of three arrays (float and int fields, and each track's
speed window as a ring of its last detections), in order of birth, and the steps above
are compiled kernels over them (numba, like the clustering): a frame's handful of
tracks cost the Python interpreter ~40 us each in plain objects, the kernels a few. The
assignment itself stays with scipy, called from Python when two gated pairs compete.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from .people import ClusterParams, Person, group_with_priors

BIG = 1e6
WINDOW_CAP = 64  # detections a speed window holds: 0.8 s of frames up to 80 Hz (beyond, the oldest go first)
REBASE_EVERY = 256  # a speed window's sums are summed afresh this often (float64 keeps its precision)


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


# --- a track: one row of F (float64) and Z (int64), its speed window one plane of W ---
(PX, PY, VX, VY, PA, PB, PC, FIRST_T, FIRST_X, FIRST_Y, LAST_T, LAST_X, LAST_Y, STATE_SINCE, HEADING,
 NEAR_SINCE, ABSENT, LAX, LAY, LBX, LBY, WT0, WX0, WY0, S0, S1, S2, S3, S4, S5) = range(30)
NF = 30
# P*: per-axis covariance (pos var, pos-vel cov, vel var); NEAR_SINCE NaN: not near another;
# L*: the legs of the last detection (NLEGS of them); W*0: origin of the window's sums S0..S5
(ID, HITS, FRAMES, CONFIRMED, WALKING, HEADING_KNOWN, NLEGS, SEEN, WLEN, WHEAD, WADDS) = range(11)
NI = 11
# --- a detection: one row of D ---
(DX, DY, DSCORE, DNLEGS, DAX, DAY, DBX, DBY, DPRIOR, DUSED) = range(10)  # DUSED: a track took it
ND = 10
# --- the parameters, one vector for the kernels ---
(P_GATE, P_GROWTH, P_MAX_GATE, P_RECENT, P_CONFIRM_HITS, P_CONFIRM_AGE, P_TENTATIVE, P_DELETE, P_REPORT, P_DECAY,
 P_BIRTH_SCORE, P_CLEAR, P_CLEAR_PAIR, P_MERGE, P_MERGE_S, P_MERGE_LEGS, P_Q, P_R, P_INIT_SPEED, P_STOP, P_WALK,
 P_HOLD, P_WINDOW, P_HEADING_SMOOTH, P_REGROUP, P_ABSENT_REPORT, P_ABSENT_DELETE, C_PRIOR_GATE, C_SINGLE, C_MARGIN,
 C_MAX_LEG, C_BANDWIDTH, C_ONE_LEG, C_TWO_LEG) = range(34)


def _param_vector(p: TrackerParams, c: ClusterParams) -> np.ndarray:
    v = np.full(C_TWO_LEG + 1, np.nan)
    for i, value in (
        (P_GATE, p.gate_m), (P_GROWTH, p.gate_growth_mps), (P_MAX_GATE, p.max_gate_m), (P_RECENT, p.recent_s),
        (P_CONFIRM_HITS, p.confirm_hits), (P_CONFIRM_AGE, p.confirm_age_s), (P_TENTATIVE, p.tentative_unseen_s),
        (P_DELETE, p.delete_unseen_s), (P_REPORT, p.report_unseen_s), (P_DECAY, p.coast_decay_s),
        (P_BIRTH_SCORE, p.birth_min_score), (P_CLEAR, p.birth_clearance_m), (P_CLEAR_PAIR, p.birth_clearance_pair_m),
        (P_MERGE, p.merge_m), (P_MERGE_S, p.merge_s), (P_MERGE_LEGS, p.merge_legs_m), (P_Q, p.q_accel),
        (P_R, p.r_meas_m), (P_INIT_SPEED, p.init_speed_std), (P_STOP, p.stop_speed), (P_WALK, p.walk_speed),
        (P_HOLD, p.state_hold_s), (P_WINDOW, p.speed_window_s), (P_HEADING_SMOOTH, p.heading_smooth),
        (P_REGROUP, float(p.regroup)), (P_ABSENT_REPORT, p.absent_report_s), (P_ABSENT_DELETE, p.absent_delete_s),
        (C_PRIOR_GATE, c.prior_gate_m), (C_SINGLE, c.single_leg_cost_m), (C_MARGIN, c.exclusive_margin_m),
        (C_MAX_LEG, c.max_leg_distance_m), (C_BANDWIDTH, c.person_bandwidth_m), (C_ONE_LEG, c.one_leg_score),
        (C_TWO_LEG, c.two_leg_score),
    ):
        v[i] = value
    assert not np.isnan(v).any(), "a kernel parameter without a value"
    return v


def detections_array(people: Sequence[Person]) -> np.ndarray:
    """People (or anything with x, y, score, legs and prior) -> D rows (at most two legs each)."""
    flat: list[float] = []
    for d in people:
        legs = d.legs
        k = len(legs)
        if k >= 2:
            (ax, ay), (bx, by) = legs[0], legs[1]
            k = 2
        elif k == 1:
            (ax, ay), = legs
            bx = by = 0.0
        else:
            ax = ay = bx = by = 0.0
        flat += (d.x, d.y, d.score, k, ax, ay, bx, by, d.prior, 0.0)
    return np.array(flat, dtype=np.float64).reshape(-1, ND)


@numba.njit(cache=True, nogil=True)
def _wrap(a):  # pragma: no cover - compiled
    return (a + math.pi) % (2 * math.pi) - math.pi


# --- kernels ---

@numba.njit(cache=True, nogil=True)
def _predict_regroup(F, Z, n, t, dt, D, pp):  # pragma: no cover - compiled
    """Steps 1 and 2: every track predicted to t; the detections' legs regrouped with the
    recently seen tracks as priors. Returns the detections and the rows of the recent tracks."""
    q = pp[P_Q]
    for r in range(n):
        if dt > 0:
            a, b, c = F[r, PA], F[r, PB], F[r, PC]
            F[r, PA] = a + 2 * dt * b + dt * dt * c + q * math.pow(dt, 3.0) / 3
            F[r, PB] = b + dt * c + q * dt * dt / 2
            F[r, PC] = c + q * dt
            F[r, PX] += dt * F[r, VX]
            F[r, PY] += dt * F[r, VY]
            if t - F[r, LAST_T] > 0.3 and pp[P_DECAY] > 0:
                f = math.exp(-dt / pp[P_DECAY])
                F[r, VX] *= f
                F[r, VY] *= f
        Z[r, SEEN] = 0
    recent = np.empty(n, np.int64)
    nrecent = 0
    prior_rows = np.empty(n, np.int64)
    npriors = 0
    for r in range(n):
        if t - F[r, LAST_T] <= pp[P_RECENT] + dt:
            recent[nrecent] = r
            nrecent += 1
            if Z[r, CONFIRMED] or Z[r, HITS] >= 2:
                prior_rows[npriors] = r
                npriors += 1
    m = D.shape[0]
    if pp[P_REGROUP] == 0.0 or m == 0 or npriors == 0:
        return D, recent[:nrecent]
    nl = 0
    for d in range(m):
        nl += max(int(D[d, DNLEGS]), 1)
    lxy = np.empty((nl, 2))
    lsc = np.empty(nl)
    k = 0
    for d in range(m):  # a detection's legs (or, without legs, its position) with its score
        c = int(D[d, DNLEGS])
        lxy[k, 0], lxy[k, 1] = (D[d, DX], D[d, DY]) if c == 0 else (D[d, DAX], D[d, DAY])
        lsc[k] = D[d, DSCORE]
        k += 1
        if c == 2:
            lxy[k, 0], lxy[k, 1] = D[d, DBX], D[d, DBY]
            lsc[k] = D[d, DSCORE]
            k += 1
    pxy = np.empty((npriors, 2))
    for i in range(npriors):
        pxy[i, 0], pxy[i, 1] = F[prior_rows[i], PX], F[prior_rows[i], PY]
    ks, ia, ib = group_with_priors(lxy, pxy, pp[C_PRIOR_GATE], pp[C_SINGLE], pp[C_MARGIN], pp[C_MAX_LEG], pp[C_BANDWIDTH])
    out = np.zeros((ks.size, ND))
    for q in range(ks.size):
        a, b = ia[q], ib[q]
        if b < 0:
            out[q, DX], out[q, DY] = lxy[a, 0], lxy[a, 1]
            out[q, DSCORE] = pp[C_ONE_LEG] * lsc[a]
            out[q, DNLEGS] = 1
            out[q, DAX], out[q, DAY] = lxy[a, 0], lxy[a, 1]
        else:
            out[q, DX], out[q, DY] = (lxy[a, 0] + lxy[b, 0]) / 2, (lxy[a, 1] + lxy[b, 1]) / 2
            out[q, DSCORE] = pp[C_TWO_LEG] * ((lsc[a] + lsc[b]) / 2)
            out[q, DNLEGS] = 2
            out[q, DAX], out[q, DAY], out[q, DBX], out[q, DBY] = lxy[a, 0], lxy[a, 1], lxy[b, 0], lxy[b, 1]
        out[q, DPRIOR] = Z[prior_rows[ks[q]], ID] if ks[q] >= 0 else -1
    return out, recent[:nrecent]


@numba.njit(cache=True, nogil=True)
def _gated_pairs(F, Z, rows, gates, D, cols, prior_bonus):  # pragma: no cover - compiled
    """(track row, detection, cost, index in rows, index in cols) of every pair of those rows
    and columns inside the track's gate (a detection regrouped with a track as its prior
    costs that track half its distance), whether two of them compete (share a track or a
    detection), and the problem's size (rows, cols)."""
    n, m = rows.size, cols.size
    pairs = np.empty((n * m, 5))
    col_taken = np.zeros(m, np.bool_)
    competing = False
    k = 0
    for i in range(n):
        r = rows[i]
        px, py, tid = F[r, PX], F[r, PY], Z[r, ID]
        row_taken = False
        for jj in range(m):
            j = cols[jj]
            c = math.hypot(px - D[j, DX], py - D[j, DY])
            if prior_bonus and D[j, DPRIOR] == tid:
                c *= 0.5
            if c <= gates[i]:
                pairs[k, 0], pairs[k, 1], pairs[k, 2], pairs[k, 3], pairs[k, 4] = r, j, c, i, jj
                k += 1
                competing = competing or row_taken or col_taken[jj]
                row_taken = col_taken[jj] = True
    return pairs[:k], competing, n, m


@numba.njit(cache=True, nogil=True)
def _cost_matrix(pairs, n, m):  # pragma: no cover - compiled
    cost = np.full((n, m), BIG)
    for q in range(pairs.shape[0]):
        cost[int(pairs[q, 3]), int(pairs[q, 4])] = pairs[q, 2]
    return cost


@numba.njit(cache=True, nogil=True)
def _chosen(pairs, cost, r, k):  # pragma: no cover - compiled
    """The pairs of an assignment (r[q], k[q]) that are inside the gates."""
    out = np.empty((r.size, pairs.shape[1]))
    c = 0
    for q in range(r.size):
        if cost[r[q], k[q]] < BIG:
            for p in range(pairs.shape[0]):
                if pairs[p, 3] == r[q] and pairs[p, 4] == k[q]:
                    out[c] = pairs[p]
                    c += 1
                    break
    return out[:c]


@numba.njit(cache=True, nogil=True)
def _hits(F, Z, W, D, matches, t, pp):  # pragma: no cover - compiled
    for q in range(matches.shape[0]):
        j = int(matches[q, 1])
        _hit(F, Z, W, int(matches[q, 0]), D, j, t, pp)
        D[j, DUSED] = 1.0


@numba.njit(cache=True, nogil=True)
def _window_term(F, W, r, k, sign):  # pragma: no cover - compiled
    """Window entry k into (sign 1) or out of (sign -1) the track's regression sums,
    relative to the sums' origin (negating a term is exact: out undoes in bit for bit)."""
    d, u, v = W[r, k, 0] - F[r, WT0], W[r, k, 1] - F[r, WX0], W[r, k, 2] - F[r, WY0]
    F[r, S0] += sign * d
    F[r, S1] += sign * u
    F[r, S2] += sign * v
    F[r, S3] += sign * (d * d)
    F[r, S4] += sign * (d * u)
    F[r, S5] += sign * (d * v)


@numba.njit(cache=True, nogil=True)
def _window_add(F, Z, W, r, t, x, y, window_s):  # pragma: no cover - compiled
    """A detection into the track's speed window: the regression's sums follow the
    detections as they come and go (relative to an origin near them, re-based now and then)."""
    cap = W.shape[1]
    ln, hd = Z[r, WLEN], Z[r, WHEAD]
    if ln == cap:  # full: the oldest goes first
        _window_term(F, W, r, hd, -1.0)
        hd = (hd + 1) % cap
        ln -= 1
    pos = (hd + ln) % cap
    W[r, pos, 0], W[r, pos, 1], W[r, pos, 2] = t, x, y
    ln += 1
    lo = t - window_s
    while W[r, hd, 0] < lo:
        _window_term(F, W, r, hd, -1.0)
        hd = (hd + 1) % cap
        ln -= 1
    Z[r, WLEN], Z[r, WHEAD] = ln, hd
    Z[r, WADDS] += 1
    if Z[r, WADDS] >= REBASE_EVERY or ln == 1:
        # re-based on the newest detection: the sums again from the window's detections
        Z[r, WADDS] = 0
        newest = (hd + ln - 1) % cap
        F[r, WT0], F[r, WX0], F[r, WY0] = W[r, newest, 0], W[r, newest, 1], W[r, newest, 2]
        F[r, S0:S5 + 1] = 0.0
        for e in range(ln):
            _window_term(F, W, r, (hd + e) % cap, 1.0)
    else:
        _window_term(F, W, r, pos, 1.0)


@numba.njit(cache=True, nogil=True)
def _speed(F, Z, W, r, window_s):  # pragma: no cover - compiled
    """Least-squares speed of the window's detections (robust to gait sway); the filter's
    speed while the window holds too little (under 3 detections or a quarter of its span)."""
    m = Z[r, WLEN]
    if m >= 3:
        cap = W.shape[1]
        hd = Z[r, WHEAD]
        if W[r, (hd + m - 1) % cap, 0] - W[r, hd, 0] >= 0.25 * window_s:
            st, sx, sy, stt, stx, sty = F[r, S0], F[r, S1], F[r, S2], F[r, S3], F[r, S4], F[r, S5]
            den = m * stt - st * st
            if den <= 0:
                return 0.0
            return math.hypot(m * stx - st * sx, m * sty - st * sy) / den
    return math.hypot(F[r, VX], F[r, VY])


@numba.njit(cache=True, nogil=True)
def _hit(F, Z, W, r, D, j, t, pp):  # pragma: no cover - compiled
    """Track r sees detection j: Kalman update (both axes share one 2x2 covariance), legs, window."""
    zx, zy = D[j, DX], D[j, DY]
    a, b, c = F[r, PA], F[r, PB], F[r, PC]
    s = a + pp[P_R] * pp[P_R]
    k0, k1 = a / s, b / s
    ix, iy = zx - F[r, PX], zy - F[r, PY]
    F[r, PX] += k0 * ix
    F[r, PY] += k0 * iy
    F[r, VX] += k1 * ix
    F[r, VY] += k1 * iy
    F[r, PA], F[r, PB], F[r, PC] = (1 - k0) * a, (1 - k0) * b, c - k1 * b
    Z[r, HITS] += 1
    F[r, LAST_T], F[r, LAST_X], F[r, LAST_Y] = t, zx, zy
    Z[r, NLEGS] = int(D[j, DNLEGS])
    F[r, LAX], F[r, LAY], F[r, LBX], F[r, LBY] = D[j, DAX], D[j, DAY], D[j, DBX], D[j, DBY]
    _window_add(F, Z, W, r, t, zx, zy, pp[P_WINDOW])
    Z[r, SEEN] = 1
    F[r, ABSENT] = 0.0


@numba.njit(cache=True, nogil=True)
def _stage1(F, Z, n, t, dt, D, pp):  # pragma: no cover - compiled
    """Steps 1-2, then stage 1's candidates: the recently seen tracks against every detection."""
    D, recent = _predict_regroup(F, Z, n, t, dt, D, pp)
    pairs, competing, nr, nc = _gated_pairs(F, Z, recent, np.full(recent.size, pp[P_GATE]), D, np.arange(D.shape[0]), True)
    return D, pairs, competing, nr, nc


@numba.njit(cache=True, nogil=True)
def _stage2(F, Z, W, n, t, D, matches, pp):  # pragma: no cover - compiled
    """Stage 1's matches applied; then stage 2's candidates: the tracks not seen now (with
    gates growing with the time unseen) against the detections left."""
    _hits(F, Z, W, D, matches, t, pp)
    coasting = np.empty(n, np.int64)
    gates = np.empty(n)
    k = 0
    for r in range(n):
        if not Z[r, SEEN]:
            coasting[k] = r
            gates[k] = min(pp[P_GATE] + pp[P_GROWTH] * (t - F[r, LAST_T]), pp[P_MAX_GATE])
            k += 1
    return _gated_pairs(F, Z, coasting[:k], gates[:k], D, np.flatnonzero(D[:, DUSED] == 0.0), False)


@numba.njit(cache=True, nogil=True)
def _motion_state(F, Z, W, r, t, first, pp):  # pragma: no cover - compiled
    v = _speed(F, Z, W, r, pp[P_WINDOW])
    if first:
        Z[r, WALKING] = 1 if v > 0.5 * (pp[P_STOP] + pp[P_WALK]) else 0
        F[r, STATE_SINCE] = t
        return
    crossing = v < pp[P_STOP] if Z[r, WALKING] else v > pp[P_WALK]
    if not crossing:
        F[r, STATE_SINCE] = t
    elif t - F[r, STATE_SINCE] >= pp[P_HOLD]:
        Z[r, WALKING] = 1 - Z[r, WALKING]
        F[r, STATE_SINCE] = t


@numba.njit(cache=True, nogil=True)
def _heading(F, Z, r, pp):  # pragma: no cover - compiled
    vx, vy = F[r, VX], F[r, VY]
    known = Z[r, HEADING_KNOWN] != 0
    have = False
    meas = 0.0
    if Z[r, WALKING] and math.hypot(vx, vy) > pp[P_STOP]:
        meas, have = math.atan2(vy, vx), True
    elif Z[r, NLEGS] == 2:
        lx, ly = F[r, LBX] - F[r, LAX], F[r, LBY] - F[r, LAY]
        if math.hypot(lx, ly) > 0.08 and known:  # a lone leg pair says nothing of front / back
            n1 = math.atan2(lx, -ly)  # one normal of the leg line; the other is n1 + pi
            if abs(_wrap(n1 - F[r, HEADING])) > math.pi / 2:
                n1 = _wrap(n1 + math.pi)
            meas, have = n1, True
    if not have:
        return
    if not known:
        F[r, HEADING], Z[r, HEADING_KNOWN] = meas, 1
    else:
        a = pp[P_HEADING_SMOOTH] if not Z[r, WALKING] else max(pp[P_HEADING_SMOOTH], 0.5)
        F[r, HEADING] = _wrap(F[r, HEADING] + a * _wrap(meas - F[r, HEADING]))


@numba.njit(cache=True, nogil=True)
def _compact(F, Z, W, n, keep):  # pragma: no cover - compiled
    w = 0
    for r in range(n):
        if keep[r]:
            if w != r:
                F[w] = F[r]
                Z[w] = Z[r]
                W[w] = W[r]
            w += 1
    return w


@numba.njit(cache=True, nogil=True)
def _births_states_merge(F, Z, W, n, t, D, matches, next_id, pp):  # pragma: no cover - compiled
    """Stage 2's matches applied, then steps 4-6: births, confirmation, motion state and
    heading, merging. Returns the number of tracks, the next id and the rows not seen now.
    F, Z and W have room for a birth per detection."""
    _hits(F, Z, W, D, matches, t, pp)
    for j in range(D.shape[0]):
        if D[j, DUSED] != 0.0 or D[j, DSCORE] < pp[P_BIRTH_SCORE]:
            continue
        # a lone leg near a track is mostly that person's other leg (or a neighbour's):
        # only a detection with both legs may start a track close to another
        clear = pp[P_CLEAR] if D[j, DNLEGS] < 2 else pp[P_CLEAR_PAIR]
        near = False
        for r in range(n):
            if math.hypot(F[r, PX] - D[j, DX], F[r, PY] - D[j, DY]) < clear:
                near = True
                break
        if near:
            continue
        r = n
        n += 1
        F[r, :] = 0.0
        Z[r, :] = 0
        F[r, PX], F[r, PY] = D[j, DX], D[j, DY]
        F[r, PA], F[r, PC] = pp[P_R] * pp[P_R], pp[P_INIT_SPEED] * pp[P_INIT_SPEED]
        F[r, FIRST_T], F[r, FIRST_X], F[r, FIRST_Y] = t, D[j, DX], D[j, DY]
        F[r, LAST_T], F[r, LAST_X], F[r, LAST_Y] = t, D[j, DX], D[j, DY]
        Z[r, NLEGS] = int(D[j, DNLEGS])
        F[r, LAX], F[r, LAY], F[r, LBX], F[r, LBY] = D[j, DAX], D[j, DAY], D[j, DBX], D[j, DBY]
        _window_add(F, Z, W, r, t, D[j, DX], D[j, DY], pp[P_WINDOW])
        F[r, STATE_SINCE] = t
        F[r, NEAR_SINCE] = np.nan
        Z[r, SEEN], Z[r, HITS], Z[r, ID] = 1, 1, next_id
        next_id += 1
    for r in range(n):
        Z[r, FRAMES] += 1
        if Z[r, FRAMES] == 1:
            continue  # born this frame
        if Z[r, CONFIRMED]:
            _motion_state(F, Z, W, r, t, False, pp)
        if Z[r, SEEN]:
            _heading(F, Z, r, pp)
        if not Z[r, CONFIRMED] and Z[r, HITS] >= pp[P_CONFIRM_HITS] and t - F[r, FIRST_T] >= pp[P_CONFIRM_AGE]:
            Z[r, CONFIRMED] = 1
            _motion_state(F, Z, W, r, t, True, pp)
            if not Z[r, HEADING_KNOWN] and math.hypot(F[r, VX], F[r, VY]) > 0.1:
                F[r, HEADING], Z[r, HEADING_KNOWN] = math.atan2(F[r, VY], F[r, VX]), 1
    # merge: two confirmed tracks on one person, the older (born first) stays
    conf = np.flatnonzero(Z[:n, CONFIRMED] != 0)
    drop = np.zeros(n, np.bool_)
    # a pair farther apart than both merge distances is not close: no distance needed
    far2 = (max(pp[P_MERGE], pp[P_MERGE_LEGS]) * (1 + 1e-9)) ** 2
    for a in range(conf.size):
        ra = conf[a]
        ax, ay = F[ra, PX], F[ra, PY]
        for b in range(a + 1, conf.size):
            rb = conf[b]
            young = rb if F[rb, FIRST_T] > F[ra, FIRST_T] else ra
            bx, by = F[rb, PX], F[rb, PY]
            if (ax - bx) ** 2 + (ay - by) ** 2 > far2:
                F[young, NEAR_SINCE] = np.nan
                continue
            d = math.hypot(ax - bx, ay - by)
            # one person split in two: each track lives on one of his legs
            one_each = Z[ra, NLEGS] <= 1 and Z[rb, NLEGS] <= 1 and Z[ra, SEEN] != 0 and Z[rb, SEEN] != 0
            if d < pp[P_MERGE] or (one_each and d < pp[P_MERGE_LEGS]):
                if math.isnan(F[young, NEAR_SINCE]):
                    F[young, NEAR_SINCE] = t
                elif t - F[young, NEAR_SINCE] >= pp[P_MERGE_S]:
                    drop[young] = True
            elif not math.isnan(F[young, NEAR_SINCE]):
                F[young, NEAR_SINCE] = np.nan
    if drop.any():
        n = _compact(F, Z, W, n, ~drop)
    return n, next_id, np.flatnonzero(Z[:n, SEEN] == 0)


# what a track reports (float and integer blocks of _retire's output)
(O_X, O_Y, O_VX, O_VY, O_HEADING, O_FIRST_X, O_FIRST_Y, O_LAST_X, O_LAST_Y, O_LAX, O_LAY, O_LBX, O_LBY) = range(13)
NOF = 13
(O_ID, O_COASTING, O_FRAMES, O_HITS, O_WALKING, O_NLEGS, O_FIRST_NS, O_LAST_NS) = range(8)
NOZ = 8


@numba.njit(cache=True, nogil=True)
def _report(F, Z, r, fo, zo, q, t0_ns):  # pragma: no cover - compiled
    fo[q, O_X], fo[q, O_Y], fo[q, O_VX], fo[q, O_VY] = F[r, PX], F[r, PY], F[r, VX], F[r, VY]
    fo[q, O_HEADING] = F[r, HEADING] if Z[r, HEADING_KNOWN] else math.atan2(F[r, VY], F[r, VX])
    fo[q, O_FIRST_X], fo[q, O_FIRST_Y] = F[r, FIRST_X], F[r, FIRST_Y]
    fo[q, O_LAST_X], fo[q, O_LAST_Y] = F[r, LAST_X], F[r, LAST_Y]
    # the frames' clock: nanoseconds after the first frame's, as Python's round() would
    zo[q, O_FIRST_NS], zo[q, O_LAST_NS] = t0_ns + round(F[r, FIRST_T] * 1e9), t0_ns + round(F[r, LAST_T] * 1e9)
    fo[q, O_LAX], fo[q, O_LAY], fo[q, O_LBX], fo[q, O_LBY] = F[r, LAX], F[r, LAY], F[r, LBX], F[r, LBY]
    zo[q, O_ID], zo[q, O_COASTING], zo[q, O_FRAMES] = Z[r, ID], 1 - Z[r, SEEN], Z[r, FRAMES]
    zo[q, O_HITS], zo[q, O_WALKING], zo[q, O_NLEGS] = Z[r, HITS], Z[r, WALKING], Z[r, NLEGS]


@numba.njit(cache=True, nogil=True)
def _retire(F, Z, W, n, t, dt, unseen, vis, t0_ns, pp):  # pragma: no cover - compiled
    """Absence in plain view, deletion, and what is reported: (float block, integer block,
    how many of their rows are reported tracks (the rest ended now), tracks left)."""
    for q in range(unseen.size):
        if vis[q]:
            F[unseen[q], ABSENT] += dt
    gone = np.zeros(n, np.bool_)
    report = np.zeros(n, np.bool_)
    nrep = nend = 0
    for r in range(n):
        limit = pp[P_DELETE] if Z[r, CONFIRMED] else pp[P_TENTATIVE]
        unseen_s = t - F[r, LAST_T]
        if unseen_s > limit or F[r, ABSENT] > pp[P_ABSENT_DELETE]:
            gone[r] = True
            nend += Z[r, CONFIRMED] != 0
        elif Z[r, CONFIRMED] and unseen_s <= pp[P_REPORT] and F[r, ABSENT] <= pp[P_ABSENT_REPORT]:
            report[r] = True
            nrep += 1
    fo, zo = np.empty((nrep + nend, NOF)), np.empty((nrep + nend, NOZ), np.int64)
    a, b = 0, nrep
    for r in range(n):
        if report[r]:
            _report(F, Z, r, fo, zo, a, t0_ns)
            a += 1
        elif gone[r] and Z[r, CONFIRMED]:
            _report(F, Z, r, fo, zo, b, t0_ns)
            b += 1
    if gone.any():
        n = _compact(F, Z, W, n, ~gone)
    return fo, zo, nrep, n


def assign(pairs: np.ndarray, competing: bool, shape: tuple[int, int],
           lsa: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The optimal assignment of a stage's gated pairs (_gated_pairs): the pairs matched."""
    if not competing:
        # no two gated pairs share a track or a detection: the optimal assignment takes
        # them all (any other leaves one unmatched, and BIG outweighs every gated cost)
        return pairs
    cost = _cost_matrix(pairs, *shape)
    r, k = lsa(cost)
    return _chosen(pairs, cost, r, k)


class Tracker:
    def __init__(self, params: TrackerParams | None = None, cluster: ClusterParams | None = None):
        # scipy.optimize takes 0.4 s to import: paid by the processes that track, not by every
        # importer of the tracker's parameters (fusion, the CLI)
        from scipy.optimize import linear_sum_assignment

        self._lsa = linear_sum_assignment
        self.p = params or TrackerParams()
        self.cp = cluster or ClusterParams()
        self._pp = _param_vector(self.p, self.cp)
        self._F = np.zeros((16, NF))
        self._Z = np.zeros((16, NI), dtype=np.int64)
        self._W = np.zeros((16, WINDOW_CAP, 3))
        self.n = 0  # tracks: rows 0..n-1, in order of birth
        self.next_id = 1
        self.t: float | None = None
        self.t0_ns: int | None = None

    # --- time: seconds since the first frame, so float64 keeps microseconds ---
    def _sec(self, t_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = int(t_ns)
        return (int(t_ns) - self.t0_ns) * 1e-9

    def _reserve(self, rows: int) -> None:
        cap = self._F.shape[0]
        if rows > cap:
            cap = max(rows, 2 * cap)
            for name in ("_F", "_Z", "_W"):
                a = getattr(self, name)
                grown = np.zeros((cap, *a.shape[1:]), dtype=a.dtype)
                grown[:self.n] = a[:self.n]
                setattr(self, name, grown)

    def _assign(self, rows: Sequence[int], people: Sequence[Person], gates: Sequence[float],
                prior_bonus: bool = False) -> list[tuple[int, int]]:
        """The (track row, detection) pairs a stage of `step` matches: tracks (rows of the
        state, e.g. in order of birth) to people inside each track's gate."""
        D = detections_array(people)
        pairs, competing, n, m = _gated_pairs(self._F, self._Z, np.asarray(rows, np.int64),
                                              np.asarray(gates, np.float64), D, np.arange(len(D)), prior_bonus)
        return [(int(r), int(j)) for r, j, *_ in assign(pairs, competing, (n, m), self._lsa).tolist()]

    def step(self, t_ns: int, people: Sequence[Person],
             visible: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[list[TrackOut], list[TrackOut]]:
        """One fused frame: (confirmed tracks reported now, tracks that ended now).

        people: people.Person, or anything with its fields (the tracking service hands over
        the detections as decoded, without copying them into Persons).
        visible: optional test of predicted positions (N, 2) -> (N,) bool, True where the
        sensors see through that place (fusion.visible); a track unseen there is gone, not
        occluded, and stops being reported at once; without it every unseen track coasts.
        """
        p = self._pp
        t = self._sec(t_ns)
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        D = detections_array(people)
        D, pairs, competing, nr, nc = _stage1(self._F, self._Z, self.n, t, dt, D, p)
        self._reserve(self.n + len(D))  # room for a birth per detection
        F, Z, W, lsa = self._F, self._Z, self._W, self._lsa
        # stage 1: recently seen tracks; stage 2: coasting ones, gap closing with a gate
        # growing with the time unseen, against the detections left
        pairs, competing, nr, nc = _stage2(F, Z, W, self.n, t, D, assign(pairs, competing, (nr, nc), lsa), p)
        self.n, self.next_id, unseen = _births_states_merge(F, Z, W, self.n, t, D,
                                                            assign(pairs, competing, (nr, nc), lsa), self.next_id, p)
        vis = visible(F[unseen, :2]) if visible is not None and unseen.size else np.zeros(unseen.size, np.bool_)
        fo, zo, nrep, self.n = _retire(F, Z, W, self.n, t, dt, unseen, np.asarray(vis, dtype=np.bool_), self.t0_ns, p)
        outs = self._outs(fo, zo)
        return outs[:nrep], outs[nrep:]

    @staticmethod
    def _outs(fo: np.ndarray, zo: np.ndarray) -> list[TrackOut]:
        return [
            TrackOut(i[O_ID], f[O_X], f[O_Y], f[O_VX], f[O_VY], f[O_HEADING], "walk" if i[O_WALKING] else "stop",
                     i[O_COASTING] != 0, i[O_FRAMES], i[O_HITS], [(f[O_LAX], f[O_LAY]), (f[O_LBX], f[O_LBY])][:i[O_NLEGS]],
                     i[O_FIRST_NS], f[O_FIRST_X], f[O_FIRST_Y], i[O_LAST_NS], f[O_LAST_X], f[O_LAST_Y])
            for f, i in zip(fo.tolist(), zo.tolist(), strict=True)
        ]

    def positions(self) -> np.ndarray:
        """(N, 2) predicted positions of the tracks, in order of birth."""
        return self._F[:self.n, :2].copy()

    def flush(self) -> list[TrackOut]:
        """End of input: every confirmed track ends (as deleted now)."""
        rows = np.flatnonzero(self._Z[:self.n, CONFIRMED] != 0)
        fo, zo = np.empty((rows.size, NOF)), np.empty((rows.size, NOZ), np.int64)
        for q, r in enumerate(rows.tolist()):
            _report(self._F, self._Z, r, fo, zo, q, self.t0_ns or 0)
        self.n = 0
        return self._outs(fo, zo)


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) the tracker's kernels and the
    clustering's now, not in a frame: a throwaway tracker through two people who approach,
    so that every stage runs, the solver's too."""
    from .people import warm_up as warm_up_clustering

    warm_up_clustering()
    tr = Tracker()
    for k in range(12):
        x = 0.6 - 0.04 * k
        tr.step(k * 40_000_000, [Person(-x, 0.0, 1.0, [(-x, 0.1), (-x, -0.1)]), Person(x, 0.0, 1.0, [(x, 0.1)])])
    tr._assign([0, 1], [Person(0.0, 0.0, 1.0, []), Person(0.1, 0.0, 1.0, [])], [1.0, 1.0])
    tr.flush()
