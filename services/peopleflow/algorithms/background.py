"""Per-beam background model of a fixed laser: the farthest stationary object each beam sees.

Pure module: arrays in, arrays out.

`fit` builds the model from a stack (or any iterable) of range arrays. Each beam keeps a
histogram of its ranges, and per histogram bin Welford's running mean and variance
(the crossroads paper's equations (1) and (2)):

    mean_n = mean_{n-1} + (r_n - mean_{n-1}) / n
    M2_n   = M2_{n-1} + (r_n - mean_{n-1}) * (r_n - mean_n),   var = M2 / (n - 1)

The background of a beam is the FARTHEST histogram peak that holds at least
`min_fraction` of the beam's scans: a person standing still in front of a wall for a
long time makes a nearer peak, never a farther one, so he is not learnt as background
as long as the wall is visible a few percent of the time. The model's mean and spread
are then the merged Welford statistics of the bins around that peak (exact, not
binned). A beam that sees nothing (no return) most of the time has an unknown (NaN)
background: anything it sees is foreground.

`update` is the optional slow, gated on-line update (users can switch it off): beams
that agree with the background are blended in with a small rate; beams that are nearer
(people, even standing still for hours) are never absorbed; a beam that sees consistently
FARTHER than its background for a while (an object that was there has gone) is reset,
since the farthest stationary object is the background.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

DEFAULT_BIN_M = 0.05
DEFAULT_STD_FLOOR_M = 0.02


@dataclass
class BackgroundModel:
    """Background range per beam. `mean` NaN = unknown (beam sees no stationary object)."""

    mean: np.ndarray  # float32 metres per beam, NaN unknown
    std: np.ndarray  # float32 metres per beam, >= std_floor
    count: np.ndarray  # int32 samples that agreed with the background, per beam
    angle_min: float  # radians
    angle_increment: float  # radians
    std_floor: float = DEFAULT_STD_FLOOR_M
    scans: int = 0  # scans the model was learnt from (fit + updates)
    # on-line update state: consecutive scans each beam read farther than its background
    far_run: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    far_sum: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))

    def __post_init__(self) -> None:
        n = len(self.mean)
        if len(self.far_run) != n:
            self.far_run = np.zeros(n, dtype=np.int32)
        if len(self.far_sum) != n:
            self.far_sum = np.zeros(n, dtype=np.float32)

    @property
    def beams(self) -> int:
        return len(self.mean)

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.beams)

    def points(self) -> np.ndarray:
        """Known background points (N, 2) in the sensor frame (x forward, y left)."""
        ok = np.isfinite(self.mean)
        a = self.angles[ok]
        r = self.mean[ok].astype(np.float64)
        return np.column_stack([r * np.cos(a), r * np.sin(a)])

    def foreground(self, ranges: np.ndarray, k: float = 3.0, min_gap: float = 0.10) -> np.ndarray:
        """Mask of beams that see something nearer than the background (by k std and min_gap)."""
        return foreground_mask(self, ranges, k=k, min_gap=min_gap)


class _Hist:
    """Per beam, per range bin: Welford count / mean / M2, plus the no-return count."""

    def __init__(self, beams: int, range_max: float, bin_m: float):
        self.bin_m = bin_m
        self.nbins = int(np.ceil(range_max / bin_m)) + 1
        self.n = np.zeros((beams, self.nbins), dtype=np.int32)
        self.mean = np.zeros((beams, self.nbins), dtype=np.float64)
        self.m2 = np.zeros((beams, self.nbins), dtype=np.float64)
        self.none = np.zeros(beams, dtype=np.int32)
        self.scans = 0
        self._beam_idx = np.arange(beams)

    def add(self, ranges: np.ndarray) -> None:
        r = np.asarray(ranges, dtype=np.float64)
        ok = np.isfinite(r) & (r > 0)
        self.none += ~ok
        b = self._beam_idx[ok]
        rv = r[ok]
        k = np.minimum((rv / self.bin_m).astype(np.int64), self.nbins - 1)
        # each beam contributes one sample per scan: (beam, bin) pairs are unique, so
        # plain fancy-indexed assignment is an exact vectorised Welford step
        n = self.n[b, k] + 1
        m = self.mean[b, k]
        delta = rv - m
        m_new = m + delta / n
        self.n[b, k] = n
        self.mean[b, k] = m_new
        self.m2[b, k] += delta * (rv - m_new)
        self.scans += 1


def fit(
    scans: Iterable[np.ndarray] | np.ndarray,
    angle_min: float,
    angle_increment: float,
    *,
    range_max: float = 30.0,
    min_fraction: float = 0.05,
    bin_m: float = DEFAULT_BIN_M,
    window_m: float = 0.15,
    std_floor: float = DEFAULT_STD_FLOOR_M,
    unknown_fraction: float = 0.5,
) -> BackgroundModel:
    """Learn the background from range arrays (metres, NaN = no return).

    min_fraction: a peak must hold this share of the scans to count as stationary.
    window_m: samples within this distance of the chosen peak make up its statistics.
    unknown_fraction: a beam without a return in more than this share of scans is unknown.
    """
    it = iter(scans)
    first = next(it, None)
    if first is None:
        raise ValueError("background fit needs at least one scan")
    first = np.asarray(first)
    if not np.isfinite(range_max) or range_max <= 0:
        range_max = 30.0
    hist = _Hist(first.shape[-1], range_max * 1.05, bin_m)
    if first.ndim == 2:  # a stack given as an array
        for row in first:
            hist.add(row)
    else:
        hist.add(first)
    for ranges in it:
        hist.add(np.asarray(ranges))
    return _model_from_hist(hist, angle_min, angle_increment, min_fraction, window_m, std_floor, unknown_fraction)


def _model_from_hist(
    h: _Hist, angle_min: float, angle_increment: float, min_fraction: float, window_m: float,
    std_floor: float, unknown_fraction: float,
) -> BackgroundModel:
    beams = h.n.shape[0]
    total = max(h.scans, 1)
    # 3-bin moving sum so a peak straddling a bin edge is not split in two
    c = h.n.astype(np.int64)
    sm = c.copy()
    sm[:, 1:] += c[:, :-1]
    sm[:, :-1] += c[:, 1:]
    need = max(1, int(np.ceil(min_fraction * total)))
    strong = sm >= need
    has = strong.any(axis=1)
    # farthest strong bin, then climb to the local maximum of the raw histogram near it
    far = h.nbins - 1 - np.argmax(strong[:, ::-1], axis=1)
    w = max(1, int(round(window_m / h.bin_m)))
    mean = np.full(beams, np.nan, dtype=np.float32)
    std = np.full(beams, std_floor, dtype=np.float32)
    count = np.zeros(beams, dtype=np.int32)
    for b in np.nonzero(has)[0]:
        lo, hi = max(0, far[b] - 2), min(h.nbins, far[b] + 3)
        peak = lo + int(np.argmax(c[b, lo:hi]))
        lo, hi = max(0, peak - w), min(h.nbins, peak + w + 1)
        n = h.n[b, lo:hi].astype(np.float64)
        ntot = n.sum()
        if ntot <= 0:
            continue
        mu = (n * h.mean[b, lo:hi]).sum() / ntot
        # Chan et al.'s merge of per-bin Welford statistics
        m2 = h.m2[b, lo:hi].sum() + (n * (h.mean[b, lo:hi] - mu) ** 2).sum()
        var = m2 / (ntot - 1) if ntot > 1 else 0.0
        mean[b] = mu
        std[b] = max(float(np.sqrt(var)), std_floor)
        count[b] = int(ntot)
    # mostly no return: the beam looks into open space (or at glass); unknown background
    unknown = h.none > unknown_fraction * total
    mean[unknown] = np.nan
    count[unknown] = 0
    std[unknown] = std_floor
    return BackgroundModel(mean, std, count, float(angle_min), float(angle_increment), std_floor, h.scans)


def foreground_mask(model: BackgroundModel, ranges: np.ndarray, k: float = 3.0, min_gap: float = 0.10) -> np.ndarray:
    """Beams with a return nearer than the background by more than max(k * std, min_gap).

    A return on a beam with unknown background is foreground.
    """
    r = np.asarray(ranges, dtype=np.float32)
    ok = np.isfinite(r) & (r > 0)
    gap = np.maximum(k * model.std, min_gap)
    with np.errstate(invalid="ignore"):
        nearer = r < model.mean - gap
    return ok & (nearer | ~np.isfinite(model.mean))


def update(
    model: BackgroundModel,
    ranges: np.ndarray,
    foreground_mask: np.ndarray | None = None,
    *,
    enabled: bool = True,
    rate: float = 0.002,
    k: float = 3.0,
    far_reset_scans: int = 600,
) -> BackgroundModel:
    """Slow, gated on-line update of `model` in place with one scan; returns the model.

    enabled=False leaves the model untouched (the paper's choice). Beams in
    `foreground_mask` (people, standing still or not) never change the model. Beams that
    agree with the background (within k std) move it by an exponentially weighted
    Welford step with weight `rate`. A beam that reads farther than its background for
    `far_reset_scans` scans in a row (e.g. a parked object left) takes the farther range.
    Beams with an unknown background stay unknown (what they see is foreground).
    """
    if not enabled:
        return model
    r = np.asarray(ranges, dtype=np.float32)
    ok = np.isfinite(r) & (r > 0)
    fg = np.zeros(len(r), dtype=bool) if foreground_mask is None else np.asarray(foreground_mask, dtype=bool)
    known = np.isfinite(model.mean)
    gate = k * model.std
    with np.errstate(invalid="ignore"):
        diff = r - model.mean
        agree = ok & known & ~fg & (np.abs(diff) <= gate)
        farther = ok & known & ~fg & (diff > np.maximum(gate, 0.10))
    # exponentially weighted mean / variance (West's incremental form of Welford)
    if agree.any():
        d = diff[agree]
        m = model.mean[agree] + rate * d
        var = (1.0 - rate) * (model.std[agree].astype(np.float64) ** 2 + rate * d.astype(np.float64) ** 2)
        model.mean[agree] = m
        model.std[agree] = np.maximum(np.sqrt(var), model.std_floor).astype(np.float32)
        model.count[agree] += 1
    # consistently farther: the old background object has gone
    run = np.where(farther, model.far_run + 1, 0).astype(np.int32)
    fsum = np.where(farther, model.far_sum + np.nan_to_num(r), 0.0).astype(np.float32)
    reset = run >= far_reset_scans
    if reset.any():
        model.mean[reset] = fsum[reset] / run[reset]
        model.std[reset] = max(model.std_floor, 0.03)
        model.count[reset] = run[reset]
        run[reset] = 0
        fsum[reset] = 0.0
    model.far_run, model.far_sum = run, fsum
    model.scans += 1
    return model
