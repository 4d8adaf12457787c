"""Leg candidates from one scan without a background model (mobile sensors). Pure.

1. Jump-distance segmentation: consecutive returns start a new segment where their
   points are farther apart than `jump_m + jump_k * r * angle_increment` (the term in r
   lets far beams, which are far apart anyway, stay together).
2. Leg filter: a leg is a short convex arc: `min_points` or more points, a chord
   (first to last point) of leg width, not flat (a wall piece of leg width is flat
   only if the sensor is far; we also ask the arc to bulge towards the sensor, which
   a corner seen from inside does not), and standing free: both neighbours of the
   segment are farther away (something behind the leg), or missing.
3. Pairing: legs closer than `pair_m` are paired into one person (the nearest pair
   first, each leg once); a paired leg scores higher than a lone one.

The result is per-segment scores in [0, 1], so a boosted classifier can replace the
hand-made rules later without changing the interface (see detectors.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .foreground import polar_to_xy


@dataclass(frozen=True)
class SegmentParams:
    jump_m: float = 0.10
    jump_k: float = 2.5  # times the beam spacing at that range
    min_points: int = 3
    min_width_m: float = 0.04
    max_width_m: float = 0.35
    max_flat_ratio: float = 0.02  # bulge / chord below this: a flat (wall) piece ... if long
    free_margin_m: float = 0.10  # neighbours must be this much farther (leg stands free)
    pair_m: float = 0.60  # max distance between the two legs of one person
    range_max_m: float = 15.0
    lone_score: float = 0.5
    paired_score: float = 0.9


@dataclass
class Segments:
    """Segmentation of one scan: points of valid beams and a segment label per point."""

    xy: np.ndarray  # (N, 2) sensor frame
    beams: np.ndarray  # (N,) beam index
    labels: np.ndarray  # (N,) segment of each point, 0..K-1
    count: int  # K


def segment(ranges: np.ndarray, angles: np.ndarray, p: SegmentParams | None = None) -> Segments:
    p = p or SegmentParams()
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0.02) & (r < p.range_max_m)
    beams = np.flatnonzero(ok)
    xy = polar_to_xy(r[beams], np.asarray(angles)[beams])
    n = len(beams)
    if n == 0:
        return Segments(xy, beams.astype(np.int32), np.zeros(0, dtype=np.int32), 0)
    inc = float(abs(angles[1] - angles[0])) if len(angles) > 1 else 0.01
    brk = np.zeros(n, dtype=bool)
    brk[0] = True
    if n > 1:
        d = np.hypot(*np.diff(xy, axis=0).T)
        rr = np.minimum(r[beams][1:], r[beams][:-1])
        skipped = np.diff(beams)
        brk[1:] = d > p.jump_m + p.jump_k * rr * inc * skipped
    labels = (np.cumsum(brk) - 1).astype(np.int32)
    return Segments(xy, beams.astype(np.int32), labels, int(labels[-1]) + 1)


def leg_segments(seg: Segments, ranges: np.ndarray, p: SegmentParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which segments look like legs: (mask over segments (K,), centres (K, 2))."""
    p = p or SegmentParams()
    k = seg.count
    if k == 0:
        return np.zeros(0, dtype=bool), np.zeros((0, 2))
    lab = seg.labels
    size = np.bincount(lab, minlength=k)
    first = np.searchsorted(lab, np.arange(k), side="left")
    last = first + size - 1
    a, b = seg.xy[first], seg.xy[last]
    chord = np.hypot(*(b - a).T)
    # bulge: the largest distance of a segment point from its chord, signed towards the sensor
    centres = np.zeros((k, 2))
    np.add.at(centres, lab, seg.xy)
    centres /= size[:, None]
    u = (b - a) / np.maximum(chord, 1e-9)[:, None]
    rel = seg.xy - a[lab]
    dist_line = rel[:, 0] * u[lab, 1] - rel[:, 1] * u[lab, 0]
    # the side of the chord the sensor (origin) is on
    side = np.sign(-a[:, 0] * u[:, 1] + a[:, 1] * u[:, 0])
    toward = dist_line * side[lab]
    bulge = np.full(k, -np.inf)
    np.maximum.at(bulge, lab, toward)
    r = np.asarray(ranges, dtype=np.float64)
    rng = np.hypot(*centres.T)
    # free standing: the beams just outside the segment are farther (or no return)
    nb = len(r)
    before = seg.beams[first] - 1
    after = seg.beams[last] + 1
    rb = np.where(before >= 0, r[np.clip(before, 0, nb - 1)], np.inf)
    ra = np.where(after < nb, r[np.clip(after, 0, nb - 1)], np.inf)
    rb = np.where(np.isfinite(rb), rb, np.inf)
    ra = np.where(np.isfinite(ra), ra, np.inf)
    free = (rb > rng + p.free_margin_m) & (ra > rng + p.free_margin_m)
    not_flat = (bulge >= p.max_flat_ratio * chord) | (chord < 2 * p.min_width_m)
    ok = (size >= p.min_points) & (chord >= p.min_width_m) & (chord <= p.max_width_m) & not_flat & free
    return ok, centres


def pair_legs(centres: np.ndarray, pair_m: float) -> list[tuple[int, int]]:
    """Greedy pairing of leg centres, nearest pairs first, each leg at most once."""
    n = len(centres)
    if n < 2:
        return []
    d = np.hypot(*(centres[:, None, :] - centres[None, :, :]).transpose(2, 0, 1))
    iu, ju = np.triu_indices(n, 1)
    dd = d[iu, ju]
    order = np.argsort(dd, kind="stable")
    used = np.zeros(n, dtype=bool)
    pairs = []
    for o in order:
        if dd[o] > pair_m:
            break
        i, j = iu[o], ju[o]
        if not used[i] and not used[j]:
            used[i] = used[j] = True
            pairs.append((int(i), int(j)))
    return pairs
