"""Foreground of one scan against a per-beam background model (pure: arrays in, arrays out).

A beam is foreground when its return is NEARER than the background by more than
`max(k_sigma * std, floor_m)` (the beam's own spread, with a floor so a very steady beam
does not turn sensor noise into people). A return FARTHER than the background is a
measurement error (a reflection, a beam through a gap that is normally closed) and is
never foreground. A beam whose background is unknown (NaN: it normally sees nothing)
is foreground when it returns anything.

Blobs of one or two points are noise (dust, the edge of a pillar flickering): a run of
foreground beams is kept only with `min_points` or more. Runs break where the beams'
points jump apart by more than `jump_m`, and may bridge `max_gap_beams` missing beams
(a dropout inside a leg does not split it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ForegroundParams:
    k_sigma: float = 3.0  # threshold in units of the beam's background spread
    floor_m: float = 0.10  # ... but never less than this
    min_points: int = 3  # drop blobs of 1-2 points
    jump_m: float = 0.25  # consecutive points farther apart than this start a new blob
    max_gap_beams: int = 1  # missing beams a blob may bridge
    range_min_m: float = 0.05  # returns nearer than this are the sensor's own housing


def threshold_mask(ranges: np.ndarray, mean: np.ndarray, std: np.ndarray, p: ForegroundParams) -> np.ndarray:
    """Beams nearer than the background by the threshold (before the blob filter)."""
    r = np.asarray(ranges, dtype=np.float64)
    m = np.asarray(mean, dtype=np.float64)
    s = np.asarray(std, dtype=np.float64)
    if r.shape != m.shape:
        raise ValueError(f"scan has {r.size} beams but the background model {m.size}")
    ok = np.isfinite(r) & (r > p.range_min_m)
    thr = np.maximum(np.where(np.isfinite(s), s, 0.0) * p.k_sigma, p.floor_m)
    with np.errstate(invalid="ignore"):
        nearer = (m - r) > thr
    return ok & (nearer | ~np.isfinite(m))


def blob_labels(beams: np.ndarray, xy: np.ndarray, jump_m: float, max_gap_beams: int) -> np.ndarray:
    """Label runs of points (sorted by beam): a new run where beams skip or points jump."""
    n = len(beams)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    brk = np.zeros(n, dtype=bool)
    brk[0] = True
    if n > 1:
        gap = np.diff(beams) > (1 + max_gap_beams)
        d = np.hypot(*np.diff(xy, axis=0).T)
        brk[1:] = gap | (d > jump_m)
    return np.cumsum(brk) - 1


def keep_blobs(labels: np.ndarray, min_points: int) -> np.ndarray:
    """Mask of points whose blob holds at least min_points points."""
    if len(labels) == 0:
        return np.zeros(0, dtype=bool)
    sizes = np.bincount(labels)
    return sizes[labels] >= min_points


def polar_to_xy(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def foreground(
    ranges: np.ndarray, angles: np.ndarray, mean: np.ndarray, std: np.ndarray, p: ForegroundParams | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foreground of a scan: (points (N, 2) sensor frame, beam indices (N,), blob label (N,))."""
    p = p or ForegroundParams()
    mask = threshold_mask(ranges, mean, std, p)
    beams = np.flatnonzero(mask)
    xy = polar_to_xy(np.asarray(ranges)[beams], np.asarray(angles)[beams])
    labels = blob_labels(beams, xy, p.jump_m, p.max_gap_beams)
    keep = keep_blobs(labels, p.min_points)
    # renumber the kept blobs 0..K-1
    kept_labels = labels[keep]
    if len(kept_labels):
        # labels come from a cumsum, so they are sorted: renumber by counting changes (np.unique sorts)
        step = np.empty(len(kept_labels), dtype=np.int64)
        step[0] = 0
        np.not_equal(kept_labels[1:], kept_labels[:-1], out=step[1:])
        kept_labels = np.cumsum(step)
    return xy[keep], beams[keep].astype(np.int32), kept_labels.astype(np.int32)
