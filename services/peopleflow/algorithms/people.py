"""The two clustering levels of the crossroads paper (pure).

Level 1, legs: mean shift of the fused foreground points with a leg-sized bandwidth.
Level 2, people: a RESTRICTED mean shift of the leg centres with a person-sized
bandwidth: a person has one leg (the other hidden, or both legs seen as one blob) or
two, so a mode that gathers more than two legs is split into pairs (nearest legs first),
and two legs farther apart than a stride are two people.

`group_legs(..., priors=...)` is the tracker's group separation: people walking side by
side have legs closer to the neighbour's than a stride, so with predicted track
positions each track first takes (at most two of) the legs near its prediction and
only the rest are grouped by mean shift.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numba
import numpy as np

from .meanshift import KERNEL_ARRAY, mean_shift_groups
from .meanshift import _kernel as _mean_shift_kernel


@dataclass(frozen=True)
class ClusterParams:
    leg_bandwidth_m: float = 0.15  # level 1 kernel radius
    person_bandwidth_m: float = 0.70  # level 2 kernel radius
    max_leg_distance_m: float = 0.85  # two legs farther apart are two people
    min_leg_points: int = 2  # leg clusters with fewer points are dropped
    one_leg_score: float = 0.6  # score of a person seen with one leg (x mean point score)
    two_leg_score: float = 1.0
    prior_gate_m: float = 0.50  # group separation: a person hypothesis this near a prediction is its
    single_leg_cost_m: float = 0.25  # extra cost of explaining a track by one leg, not two
    exclusive_margin_m: float = 0.15  # a leg goes to a prior at most this farther than its nearest


@dataclass(slots=True)
class Leg:
    x: float
    y: float
    n: int  # points
    score: float  # mean point score
    sensors: frozenset[str] = frozenset()
    width: float = math.nan  # extent of its points (the diagonal of their box): the leg's chord


@dataclass(slots=True)
class Person:
    x: float
    y: float
    score: float
    legs: list[tuple[float, float]] = field(default_factory=list)
    sensors: frozenset[str] = frozenset()
    prior: int = -1  # index of the prior (track) that claimed these legs, -1 none
    leg_widths: list[float] = field(default_factory=list)  # of the legs, in their order (NaN: unknown)


def cluster_legs(
    points: np.ndarray, scores: np.ndarray | None = None, sensor_of: np.ndarray | None = None,
    sensor_names: tuple[str, ...] = (), p: ClusterParams | None = None,
) -> list[Leg]:
    """Level 1: leg clusters of the fused points (site frame)."""
    return cluster_legs_frames([points], [scores], [sensor_of], [sensor_names], p)[0]


def cluster_legs_frames(
    points: Sequence[np.ndarray], scores: Sequence[np.ndarray | None], sensor_of: Sequence[np.ndarray | None],
    sensor_names: Sequence[tuple[str, ...]], p: ClusterParams | None = None,
) -> list[list[Leg]]:
    """Level 1 for many frames in one mean shift (each frame clustered as if alone)."""
    p = p or ClusterParams()
    pts = [np.asarray(a, dtype=np.float64).reshape(-1, 2) for a in points]
    out: list[list[Leg]] = [[] for _ in pts]
    sizes = np.array([len(a) for a in pts])
    if not sizes.sum():
        return out
    frame = np.repeat(np.arange(len(pts)), sizes)
    xy = np.concatenate(pts)
    sc = (np.ones(len(xy)) if all(s is None for s in scores) else
          np.concatenate([np.ones(len(a)) if s is None else np.asarray(s, dtype=np.float64) for a, s in zip(pts, scores, strict=True)]))
    labels, _, cframe = mean_shift_groups(xy, frame, p.leg_bandwidth_m)
    k = len(cframe)
    n = np.bincount(labels, minlength=k)
    cx = np.bincount(labels, xy[:, 0], minlength=k)
    cy = np.bincount(labels, xy[:, 1], minlength=k)
    ss = np.bincount(labels, sc, minlength=k)
    # each leg's extent: the diagonal of its points' box (the chord of the arc a laser sees)
    lo = np.full((k, 2), np.inf)
    hi = np.full((k, 2), -np.inf)
    np.minimum.at(lo, labels, xy)
    np.maximum.at(hi, labels, xy)
    wl = np.hypot(*(hi - lo).T).tolist()
    # which sensors saw each leg: one bincount per sensor name, not np.unique per leg
    names: dict[str, int] = {}
    so = np.full(len(xy), -1, dtype=np.int64)
    at = 0
    for a, sof, sn in zip(pts, sensor_of, sensor_names, strict=True):
        if sof is not None and len(sn):
            ids = np.array([names.setdefault(nm, len(names)) for nm in sn], dtype=np.int64)
            so[at:at + len(a)] = ids[np.asarray(sof, dtype=np.int64)]
        at += len(a)
    # each leg's sensors as a bit set (names in order of first appearance), one frozenset per set
    ml = [0] * k
    for j in names.values():
        for i in np.flatnonzero(np.bincount(labels[so == j], minlength=k)).tolist():
            ml[i] |= 1 << j
    sets: dict[int, frozenset[str]] = {}
    order = list(names)
    nl, xl, yl, sl, fl = n.tolist(), cx.tolist(), cy.tolist(), ss.tolist(), cframe.tolist()
    for i in np.flatnonzero(n >= p.min_leg_points).tolist():
        m = nl[i]
        bits = ml[i]
        seen = sets.get(bits)
        if seen is None:
            seen = sets[bits] = frozenset(nm for b, nm in enumerate(order) if bits >> b & 1)
        out[fl[i]].append(Leg(xl[i] / m, yl[i] / m, m, sl[i] / m, seen, wl[i]))
    return out


@numba.njit(cache=True, nogil=True)
def _best_pairing(d, max_d, pi, pj):  # pragma: no cover - compiled
    """The best pairing of m <= 8 legs (distances d): the most pairs of legs at most max_d
    apart, then the least total leg distance. Writes the pairs to pi, pj; returns their count.

    Depth first, lowest free leg first (alone, then with each later leg in turn), kept on
    a strict improvement, a branch cut when it cannot beat the best. An explicit stack, not
    recursion: numba's disk cache does not hold recursive functions.
    """
    m = d.shape[0]
    rest = np.zeros(m + 2, np.int64)  # per depth: the free legs (bit set)
    npairs = np.zeros(m + 2, np.int64)
    cost = np.zeros(m + 2)
    leg = np.zeros(m + 2, np.int64)  # the leg this depth places
    nxt = np.zeros(m + 2, np.int64)  # 0: not entered yet; else the next partner to try
    cur_i = np.empty(m // 2 + 1, np.int64)
    cur_j = np.empty(m // 2 + 1, np.int64)
    best_n, best_cost = 0, 0.0
    rest[0] = (1 << m) - 1
    top = 0
    while top >= 0:
        r = rest[top]
        if nxt[top] == 0:
            left = 0
            b = r
            while b:
                left += b & 1
                b >>= 1
            bound = npairs[top] + left // 2
            if bound < best_n or (bound == best_n and cost[top] >= best_cost):
                top -= 1  # cannot beat the best: not more pairs, and distances only add
                continue
            if r == 0:
                best_n, best_cost = npairs[top], cost[top]
                pi[:best_n] = cur_i[:best_n]
                pj[:best_n] = cur_j[:best_n]
                top -= 1
                continue
            i = 0
            while not (r >> i) & 1:
                i += 1
            leg[top], nxt[top] = i, i + 1
            # first the leg alone
            rest[top + 1], npairs[top + 1], cost[top + 1], nxt[top + 1] = r & ~(1 << i), npairs[top], cost[top], 0
            top += 1
            continue
        i = leg[top]
        others = r & ~(1 << i)
        j = nxt[top]
        while j < m and not ((others >> j) & 1 and d[i, j] <= max_d):
            j += 1
        if j >= m:
            top -= 1
            continue
        nxt[top] = j + 1
        k = npairs[top]
        cur_i[k], cur_j[k] = i, j
        rest[top + 1], npairs[top + 1], cost[top + 1], nxt[top + 1] = others & ~(1 << j), k + 1, cost[top] + d[i, j], 0
        top += 1
    return best_n


@numba.njit(cache=True, nogil=True)
def _split_modes(xy, labels, max_d):  # pragma: no cover - compiled
    """The restricted part of level 2: the legs of each mode (labels) split into people of
    one or two legs. Returns (a, b) leg indices per person, b = -1 for one leg, by mode
    (ascending label), in each mode its pairs first, then its lone legs.

    A mode's pairing: the most pairs (legs at most max_d apart), then the least total leg
    distance; exhaustive for the handful of legs a mode gathers, greedy (nearest pairs
    first) beyond 8 legs."""
    n = xy.shape[0]
    order = np.argsort(labels, kind="mergesort")
    out_a = np.empty(n, np.int64)
    out_b = np.empty(n, np.int64)
    k = 0
    g0 = 0
    while g0 < n:
        g1 = g0
        while g1 < n and labels[order[g1]] == labels[order[g0]]:
            g1 += 1
        idx = order[g0:g1]
        m = g1 - g0
        d = np.empty((m, m))
        for i in range(m):
            for j in range(m):
                d[i, j] = math.hypot(xy[idx[i], 0] - xy[idx[j], 0], xy[idx[i], 1] - xy[idx[j], 1])
        pi = np.empty(m // 2 + 1, np.int64)
        pj = np.empty(m // 2 + 1, np.int64)
        npairs = 0
        if m == 2:
            if d[0, 1] <= max_d:
                pi[0], pj[0] = 0, 1
                npairs = 1
        elif 2 < m <= 8:
            npairs = _best_pairing(d, max_d, pi, pj)
        elif m > 8:
            cand = np.empty(m * (m - 1) // 2)
            ci = np.empty(m * (m - 1) // 2, np.int64)
            cj = np.empty(m * (m - 1) // 2, np.int64)
            c = 0
            for i in range(m):
                for j in range(i + 1, m):
                    cand[c], ci[c], cj[c] = d[i, j], i, j
                    c += 1
            taken = np.zeros(m, np.bool_)
            for o in np.argsort(cand, kind="mergesort"):
                if cand[o] > max_d:
                    break
                if not taken[ci[o]] and not taken[cj[o]]:
                    taken[ci[o]] = taken[cj[o]] = True
                    pi[npairs], pj[npairs] = ci[o], cj[o]
                    npairs += 1
        used = np.zeros(m, np.bool_)
        for q in range(npairs):
            out_a[k], out_b[k] = idx[pi[q]], idx[pj[q]]
            used[pi[q]] = used[pj[q]] = True
            k += 1
        for i in range(m):
            if not used[i]:
                out_a[k], out_b[k] = idx[i], -1
                k += 1
        g0 = g1
    return out_a[:k], out_b[:k]


def _person(legs: list[Leg], members: list[int] | tuple[int, ...], p: ClusterParams, prior: int = -1) -> Person:
    """A person of one leg or two (what _split_modes and the priors make)."""
    if len(members) == 1:
        a = legs[members[0]]
        return Person(float(a.x), float(a.y), float(p.one_leg_score * a.score), [(a.x, a.y)], a.sensors, prior,
                      [float(a.width)])
    a, b = legs[members[0]], legs[members[1]]
    return Person(float((a.x + b.x) / 2), float((a.y + b.y) / 2), float(p.two_leg_score * ((a.score + b.score) / 2)),
                  [(a.x, a.y), (b.x, b.y)], a.sensors | b.sensors, prior, [float(a.width), float(b.width)])


def group_legs(legs: list[Leg], p: ClusterParams | None = None, priors: np.ndarray | None = None) -> list[Person]:
    """Level 2: legs into people of one or two legs (optionally guided by track predictions).

    With priors (predicted positions of tracked people), each prior first takes the
    person hypothesis that fits it best: a pair of legs (at most a stride apart) whose
    centre is near the prediction, or a single leg near it at a cost `single_leg_cost_m`
    higher (so one person's two legs stay one person); hypotheses are taken greedily,
    cheapest first, each leg and prior once. The legs left over are grouped by the
    restricted mean shift. Without priors this is group_legs_frames of one frame.
    """
    p = p or ClusterParams()
    if not legs:
        return []
    if priors is None or not len(priors):
        return group_legs_frames([legs], p)[0]  # the one level-2 path fusion runs
    xy = np.array([v for lg in legs for v in (lg.x, lg.y)], dtype=np.float64).reshape(-1, 2)
    # floats and one array type whatever the caller gave: numba compiles anew for each type
    pri = np.require(np.asarray(priors, dtype=np.float64).reshape(-1, 2), requirements=KERNEL_ARRAY)
    ks, ia, ib = group_with_priors(xy, pri, float(p.prior_gate_m), float(p.single_leg_cost_m),
                                   float(p.exclusive_margin_m), float(p.max_leg_distance_m),
                                   float(p.person_bandwidth_m))
    return [_person(legs, (i,) if j < 0 else (i, j), p, prior=k)
            for k, i, j in zip(ks.tolist(), ia.tolist(), ib.tolist(), strict=True)]


@numba.njit(cache=True, nogil=True)
def group_with_priors(xy, priors, gate, single, margin, max_leg, bandwidth):  # pragma: no cover - compiled
    """group_legs with priors on leg positions (N, 2): (prior or -1, leg, other leg or -1) of
    each person, the priors' people first (in the order taken), then those of the legs left
    over, grouped by the restricted mean shift. Compiled whole: the tracker runs it per frame."""
    tk, ti, tj, free = _match_priors(xy, priors, gate, single, margin, max_leg)
    rest = np.flatnonzero(free)
    nr = rest.size
    if nr == 0:
        return tk, ti, tj
    sub = np.empty((nr, 2))
    for q in range(nr):
        sub[q, 0], sub[q, 1] = xy[rest[q], 0], xy[rest[q], 1]
    labels, _, _ = _mean_shift_kernel(sub, np.ones(nr), np.array([0, nr], dtype=np.int64), bandwidth, 50, bandwidth * 1e-3)
    a, b = _split_modes(sub, labels, max_leg)
    nt, m = tk.size, a.size
    ks, ia, ib = np.empty(nt + m, np.int64), np.empty(nt + m, np.int64), np.empty(nt + m, np.int64)
    ks[:nt], ia[:nt], ib[:nt] = tk, ti, tj
    for q in range(m):
        ks[nt + q], ia[nt + q] = -1, rest[a[q]]
        ib[nt + q] = rest[b[q]] if b[q] >= 0 else -1
    return ks, ia, ib


@numba.njit(cache=True, nogil=True)
def _match_priors(xy, priors, gate, single, margin, max_leg):  # pragma: no cover - compiled
    """The prior step of group_legs: (prior, leg, other leg or -1) of each hypothesis taken, in
    the order taken, and the mask of the legs left free.

    A leg may only go to a prior about as near as its nearest one (within `margin`): the
    middle one of three people abreast must not take a leg of each neighbour as its pair.
    """
    n, m = xy.shape[0], priors.shape[0]
    reach = gate + 0.5 * max_leg
    d = np.empty((n, m))
    ok = np.zeros((n, m), dtype=np.bool_)  # leg i may go to prior k
    cap = n * m + m * (n * (n - 1)) // 2  # every single leg and every pair, for every prior
    c_cost, c_k, c_i, c_j = np.empty(cap), np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
    nc = 0
    for i in range(n):
        lim = np.inf
        for k in range(m):
            d[i, k] = math.hypot(xy[i, 0] - priors[k, 0], xy[i, 1] - priors[k, 1])
            lim = min(lim, d[i, k])
        lim += margin
        for k in range(m):
            if d[i, k] <= lim:
                if d[i, k] <= gate:
                    c_cost[nc], c_k[nc], c_i[nc], c_j[nc] = d[i, k] + single, k, i, -1
                    nc += 1
                ok[i, k] = d[i, k] <= reach
    for k in range(m):
        for i in range(n):
            if not ok[i, k]:
                continue
            for j in range(i + 1, n):
                if not ok[j, k] or math.hypot(xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]) > max_leg:
                    continue
                c = math.hypot(0.5 * (xy[i, 0] + xy[j, 0]) - priors[k, 0], 0.5 * (xy[i, 1] + xy[j, 1]) - priors[k, 1])
                if c <= gate:
                    c_cost[nc], c_k[nc], c_i[nc], c_j[nc] = c, k, i, j
                    nc += 1
    c_cost, c_k, c_i, c_j = c_cost[:nc], c_k[:nc], c_i[:nc], c_j[:nc]
    # cheapest first; ties by prior, then a single leg before a pair, then by the legs
    o = np.argsort(c_j, kind="mergesort")
    o = o[np.argsort(c_i[o], kind="mergesort")]
    o = o[np.argsort(c_k[o], kind="mergesort")]
    o = o[np.argsort(c_cost[o], kind="mergesort")]
    free = np.ones(n, dtype=np.bool_)
    used = np.zeros(m, dtype=np.bool_)
    tk, ti, tj = np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64)
    nt = 0
    for q in o:
        k, i, j = c_k[q], c_i[q], c_j[q]
        if used[k] or not free[i] or (j >= 0 and not free[j]):
            continue
        used[k] = True
        free[i] = False
        if j >= 0:
            free[j] = False
        tk[nt], ti[nt], tj[nt] = k, i, j
        nt += 1
    return tk[:nt], ti[:nt], tj[:nt], free


def group_legs_frames(legs: Sequence[list[Leg]], p: ClusterParams | None = None) -> list[list[Person]]:
    """Level 2 (no priors) for many frames in one mean shift (each frame grouped as if alone)."""
    p = p or ClusterParams()
    out: list[list[Person]] = [[] for _ in legs]
    sizes = [len(lg) for lg in legs]
    if not sum(sizes):
        return out
    flat = [lg for frame in legs for lg in frame]
    xy = np.array([v for lg in flat for v in (lg.x, lg.y)], dtype=np.float64).reshape(-1, 2)
    frame_of = np.repeat(np.arange(len(legs)), sizes)
    labels, _, _ = mean_shift_groups(xy, frame_of, p.person_bandwidth_m)
    # a frame's modes are numbered after the previous frame's: people come out frame by frame
    a, b = _split_modes(xy, labels, float(p.max_leg_distance_m))
    fl = frame_of.tolist()
    for i, j in zip(a.tolist(), b.tolist(), strict=True):
        out[fl[i]].append(_person(flat, (i,) if j < 0 else (i, j), p))
    return out


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) the clustering kernels now, not in a frame."""
    legs = [Leg(0.0, 0.0, 5, 1.0), Leg(0.3, 0.0, 5, 1.0), Leg(0.6, 0.0, 5, 1.0)]
    group_legs_frames([legs])
    group_legs(legs, priors=np.array([[0.15, 0.0], [5.0, 5.0]]))
