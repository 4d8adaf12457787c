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

from .meanshift import mean_shift, mean_shift_groups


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


@dataclass
class Leg:
    x: float
    y: float
    n: int  # points
    score: float  # mean point score
    sensors: frozenset[str] = frozenset()


@dataclass
class Person:
    x: float
    y: float
    score: float
    legs: list[tuple[float, float]] = field(default_factory=list)
    sensors: frozenset[str] = frozenset()
    prior: int = -1  # index of the prior (track) that claimed these legs, -1 none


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
    sc = np.concatenate([np.ones(len(a)) if s is None else np.asarray(s, dtype=np.float64) for a, s in zip(pts, scores, strict=True)])
    labels, _, cframe = mean_shift_groups(xy, frame, p.leg_bandwidth_m)
    k = len(cframe)
    n = np.bincount(labels, minlength=k)
    cx = np.bincount(labels, xy[:, 0], minlength=k)
    cy = np.bincount(labels, xy[:, 1], minlength=k)
    ss = np.bincount(labels, sc, minlength=k)
    # which sensors saw each leg: one bincount per sensor name, not np.unique per leg
    names: dict[str, int] = {}
    so = np.full(len(xy), -1, dtype=np.int64)
    at = 0
    for a, sof, sn in zip(pts, sensor_of, sensor_names, strict=True):
        if sof is not None and len(sn):
            ids = np.array([names.setdefault(nm, len(names)) for nm in sn], dtype=np.int64)
            so[at:at + len(a)] = ids[np.asarray(sof, dtype=np.int64)]
        at += len(a)
    seen: list[list[str]] = [[] for _ in range(k)]
    for name, j in names.items():
        for i in np.flatnonzero(np.bincount(labels[so == j], minlength=k)).tolist():
            seen[i].append(name)
    nl, xl, yl, sl, fl = n.tolist(), cx.tolist(), cy.tolist(), ss.tolist(), cframe.tolist()
    for i in np.flatnonzero(n >= p.min_leg_points).tolist():
        m = nl[i]
        out[fl[i]].append(Leg(xl[i] / m, yl[i] / m, int(m), sl[i] / m, frozenset(seen[i])))
    return out


def _split_group(idx: list[int], xy: np.ndarray, max_d: float) -> list[list[int]]:
    """At most two legs per person: the pairing with the most pairs, then the least total
    leg distance (exhaustive for the small groups a mode gathers; greedy beyond 8 legs)."""
    if len(idx) == 1:
        return [idx]
    if len(idx) == 2:
        a, b = idx
        return [idx] if math.hypot(xy[a, 0] - xy[b, 0], xy[a, 1] - xy[b, 1]) <= max_d else [[a], [b]]
    n = len(idx)
    if n <= 8:
        # plain Python: a mode gathers a handful of legs
        sub = xy[idx].tolist()
        d = [[math.hypot(ax - bx, ay - by) for bx, by in sub] for ax, ay in sub]
        best: tuple[int, float, list[tuple[int, int]]] = (0, 0.0, [])

        def search(rest: tuple[int, ...], pairs: list[tuple[int, int]], cost: float) -> None:
            nonlocal best
            bound = len(pairs) + len(rest) // 2
            if bound < best[0] or (bound == best[0] and cost >= best[1]):
                return  # cannot beat the best: not more pairs, and distances only add
            if not rest:
                if len(pairs) > best[0] or (len(pairs) == best[0] and cost < best[1]):
                    best = (len(pairs), cost, list(pairs))
                return
            i, others = rest[0], rest[1:]
            search(others, pairs, cost)  # i stays alone
            di = d[i]
            for j in others:
                if di[j] <= max_d:
                    search(tuple(k for k in others if k != j), [*pairs, (i, j)], cost + di[j])

        search(tuple(range(n)), [], 0.0)
        chosen = best[2]
    else:
        sub = xy[idx]
        d = np.hypot(*(sub[:, None, :] - sub[None, :, :]).transpose(2, 0, 1))
        iu, ju = np.triu_indices(n, 1)
        order = np.argsort(d[iu, ju], kind="stable")
        taken = np.zeros(n, dtype=bool)
        chosen = []
        for o in order:
            i, j = int(iu[o]), int(ju[o])
            if d[i, j] > max_d:
                break
            if not taken[i] and not taken[j]:
                taken[i] = taken[j] = True
                chosen.append((i, j))
    used = {k for pr in chosen for k in pr}
    out = [[idx[i], idx[j]] for i, j in chosen]
    out.extend([[idx[i]] for i in range(n) if i not in used])
    return out


def _person(legs: list[Leg], members: list[int] | tuple[int, ...], p: ClusterParams, prior: int = -1) -> Person:
    """A person of one leg or two (what _split_group and the priors make)."""
    if len(members) == 1:
        a = legs[members[0]]
        return Person(float(a.x), float(a.y), float(p.one_leg_score * a.score), [(a.x, a.y)], a.sensors, prior)
    a, b = legs[members[0]], legs[members[1]]
    return Person(float((a.x + b.x) / 2), float((a.y + b.y) / 2), float(p.two_leg_score * ((a.score + b.score) / 2)),
                  [(a.x, a.y), (b.x, b.y)], a.sensors | b.sensors, prior)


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
    taken_k, taken_i, taken_j, free = _match_priors(
        xy, np.ascontiguousarray(priors, dtype=np.float64).reshape(-1, 2), p.prior_gate_m, p.single_leg_cost_m,
        p.exclusive_margin_m, p.max_leg_distance_m)
    people = [_person(legs, (i,) if j < 0 else (i, j), p, prior=k)
              for k, i, j in zip(taken_k.tolist(), taken_i.tolist(), taken_j.tolist(), strict=True)]
    rest = [i for i, f in enumerate(free.tolist()) if f]
    if rest:
        labels, _ = mean_shift(xy[rest], p.person_bandwidth_m)
        people.extend(_people_of_modes(legs, rest, labels.tolist(), xy, p))
    return people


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
    xy = np.array([[lg.x, lg.y] for frame in legs for lg in frame])
    labels, _, _ = mean_shift_groups(xy, np.repeat(np.arange(len(legs)), sizes), p.person_bandwidth_m)
    at = 0
    lab = labels.tolist()
    for f, frame in enumerate(legs):
        m = len(frame)
        if m:
            out[f] = _people_of_modes(frame, list(range(m)), lab[at:at + m], xy[at:at + m], p)
        at += m
    return out


def _people_of_modes(legs: list[Leg], members: list[int], labels: list[int], xy: np.ndarray, p: ClusterParams) -> list[Person]:
    """The restricted part of level 2: each mode's legs split into people of one or two legs."""
    groups: dict[int, list[int]] = {}
    for i, lab in zip(members, labels, strict=True):
        groups.setdefault(lab, []).append(i)
    people = []
    for lab in sorted(groups):
        for grp in _split_group(groups[lab], xy, p.max_leg_distance_m):
            people.append(_person(legs, grp, p))
    return people
