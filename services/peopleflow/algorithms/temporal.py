"""Clock offset between two sensors by correlating what they see move, coarse to fine.

Pure module: arrays in, arrays out.

Fixed sensors (`foreground_offset`): each sensor's foreground points (what is not its
background: people walking), already put into the common site frame, become an
activity signal per grid cell of the area both sensors watch: the share of time the
cell is occupied. The clock offset is the time shift that best correlates the two
sensors' signals (Pearson over cells x time), searched coarse to fine as the crossroads
paper does: steps of 60 s, 10 s, 1 s, 0.1 s, 0.01 s and 1 ms, each level searching a few
steps of the previous one around its best. Coarse levels compare time-binned occupancy;
levels finer than the scan period interpolate one sensor's signal at the other's scan
times, and the last level fits a parabola through the peak.

Sensors moving together (`signal_offset`): any scalar signal both see alike, e.g. the
platform's yaw rate from each sensor's own scan-to-scan motion, correlated the same way.

Convention: the offset returned is what is added to the second sensor's stamps to put
them on the first (reference) sensor's clock: t_ref = t_other + offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LEVELS_S = (60.0, 10.0, 1.0, 0.1, 0.01, 0.001)


@dataclass
class Foreground:
    """One sensor's moving points in the common frame: per scan a stamp, per point its scan."""

    stamps_ns: np.ndarray  # int64, per scan, the sensor's own clock
    scan_index: np.ndarray  # int, per point: index into stamps_ns
    xy: np.ndarray  # (N, 2) float, common frame


@dataclass
class OffsetResult:
    offset_s: float  # t_ref = t_other + offset_s
    score: float  # correlation at the offset (0..1)
    peak_ratio: float  # best / best outside the main peak at the first level (>1: distinct)
    levels: list[tuple[float, float, float]] = field(default_factory=list)  # (step s, offset s, score); step 0 = peak fit
    cells: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def offset_ms(self) -> float:
        return self.offset_s * 1e3


# ---------------------------------------------------------------------------- signals

class _Signal:
    """A sparse (samples x channels) signal with sample times in seconds, sorted by time.

    Activity signals are mostly zero (a cell is empty most of the time), so only the
    non-zero entries are kept: (sample row, channel, value).
    """

    def __init__(self, t: np.ndarray, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, channels: int):
        t = np.asarray(t, dtype=np.float64)
        order = np.argsort(t, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        self.t = t[order]
        self.rows = rank[np.asarray(rows, dtype=np.int64)]
        self.cols = np.asarray(cols, dtype=np.int64)
        self.vals = np.asarray(vals, dtype=np.float64)
        self.channels = int(channels)
        dt = np.diff(self.t)
        self.period = float(np.median(dt)) if len(dt) else 1.0
        self.gap = np.concatenate([dt, [np.inf]])  # to the next sample
        # (row, channel) -> value lookup for interpolation
        self.keys = self.rows * self.channels + self.cols
        o = np.argsort(self.keys, kind="stable")
        self.keys, self.kvals = self.keys[o], self.vals[o]
        # channel means over all samples (interpolated levels use them for centring)
        n = max(len(self.t), 1)
        self.mean = np.bincount(self.cols, self.vals, minlength=self.channels) / n
        # per row j: sum over channels of v[j] * v[j + 1] (for interpolated sums of squares)
        nxt = self.lookup(self.rows + 1, self.cols) if len(self.keys) else np.zeros(0)
        self.cross = np.bincount(self.rows, self.vals * nxt, minlength=len(self.t)) if len(self.t) else np.zeros(0)

    @classmethod
    def dense(cls, t: np.ndarray, v: np.ndarray) -> _Signal:
        v = np.asarray(v, dtype=np.float64).reshape(len(t), -1)
        r, c = np.nonzero(v != 0)
        return cls(t, r, c, v[r, c], v.shape[1])

    def lookup(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        k = rows * self.channels + cols
        pos = np.searchsorted(self.keys, k)
        pos = np.minimum(pos, len(self.keys) - 1)
        hit = self.keys[pos] == k if len(self.keys) else np.zeros(len(k), bool)
        return np.where(hit, self.kvals[pos] if len(self.keys) else 0.0, 0.0)


def occupancy(fg_ref: Foreground, fg_other: Foreground, cell: float = 0.25, min_hits: int = 3
              ) -> tuple[_Signal, _Signal, int]:
    """Per-scan binary occupancy of the grid cells that BOTH sensors saw foreground in."""
    keys = []
    for fg in (fg_ref, fg_other):
        ij = np.floor(np.asarray(fg.xy, dtype=np.float64) / cell).astype(np.int64)
        keys.append(ij[:, 0] * 1_000_003 + ij[:, 1])
    ua, ca = np.unique(keys[0], return_counts=True)
    ub, cb = np.unique(keys[1], return_counts=True)
    shared = np.intersect1d(ua[ca >= min_hits], ub[cb >= min_hits])
    sigs = []
    for fg, k in zip((fg_ref, fg_other), keys, strict=True):
        pos = np.searchsorted(shared, k)
        ok = (pos < len(shared)) & (shared[np.minimum(pos, max(len(shared) - 1, 0))] == k) if len(shared) else np.zeros(len(k), bool)
        rows = np.asarray(fg.scan_index, dtype=np.int64)[ok]
        pair = np.unique(rows * max(len(shared), 1) + pos[ok])  # occupied (scan, cell) once
        n = max(len(shared), 1)
        t = np.asarray(fg.stamps_ns, dtype=np.int64)
        sigs.append((t, pair // n, pair % n))
    return sigs[0], sigs[1], len(shared)


# ---------------------------------------------------------------------------- scores

def _binned(sig: _Signal, shift: float, t0: float, w: float, nbins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean of the signal per time bin [t0 + k w, t0 + (k+1) w) after shifting its times.

    Returns (bin, channel, value) of the non-zero bins and the samples per bin.
    """
    kb = np.floor((sig.t + shift - t0) / w).astype(np.int64)
    ok = (kb >= 0) & (kb < nbins)
    n = np.bincount(kb[ok], minlength=nbins).astype(np.float64)
    kr = kb[sig.rows]
    okr = (kr >= 0) & (kr < nbins)
    key = kr[okr] * sig.channels + sig.cols[okr]
    u, inv = np.unique(key, return_inverse=True)
    sums = np.bincount(inv.ravel(), sig.vals[okr], minlength=len(u))
    b = u // sig.channels
    return b, u % sig.channels, sums / np.maximum(n[b], 1), n


def _sparse_pearson(ka: np.ndarray, va: np.ndarray, kb: np.ndarray, vb: np.ndarray,
                    chan_a: np.ndarray, chan_b: np.ndarray, channels: int, nrows: int) -> float:
    """Pearson correlation of two sparse (rows x channels) blocks, each channel's mean removed.

    ka / kb are the sorted flat keys (row * channels + channel) of the non-zeros.
    """
    if nrows < 3:
        return -1.0
    common, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
    sab = float((va[ia] * vb[ib]).sum())
    sa = np.bincount(chan_a, va, minlength=channels)
    sb = np.bincount(chan_b, vb, minlength=channels)
    cov = sab - float((sa * sb).sum()) / nrows
    var_a = float((va ** 2).sum()) - float((sa ** 2).sum()) / nrows
    var_b = float((vb ** 2).sum()) - float((sb ** 2).sum()) / nrows
    den = np.sqrt(max(var_a, 0.0) * max(var_b, 0.0))
    return cov / den if den > 0 else -1.0


def _score_binned(ref: _Signal, oth: _Signal, tau: float, w: float, min_overlap_s: float,
                  cache: dict | None = None) -> float:
    t0 = ref.t[0]
    nb = int(np.ceil((ref.t[-1] - t0) / w)) + 1
    key = ("ref", w)
    if cache is not None and key in cache:
        a = cache[key]
    else:
        a = _binned(ref, 0.0, t0, w, nb)
        if cache is not None:
            cache[key] = a
    b = _binned(oth, tau, t0, w, nb)
    both = (a[3] > 0) & (b[3] > 0)
    nrows = int(both.sum())
    if nrows * w < min_overlap_s:
        return -1.0
    ma = both[a[0]]
    mb = both[b[0]]
    ka = a[0][ma] * ref.channels + a[1][ma]
    kb = b[0][mb] * ref.channels + b[1][mb]
    return _sparse_pearson(ka, a[2][ma], kb, b[2][mb], a[1][ma], b[1][mb], ref.channels, nrows)


def _score_interp(ref: _Signal, oth: _Signal, tau: float, min_overlap_s: float) -> float:
    """Pearson correlation of ref's samples with oth's signal linearly interpolated at the
    same instants, over the samples where both exist; exact, from sparse sums only.

    With b_i = (1 - alpha_i) B[j_i] + alpha_i B[j_i + 1], every sum of b (per channel) and
    of b squared is a weighted sum over oth's non-zeros (plus the products of consecutive
    rows, precomputed), so nothing dense is ever built.
    """
    u = ref.t - tau  # ref's sample times on oth's clock
    j = np.searchsorted(oth.t, u, side="right") - 1
    ok = (j >= 0) & (j < len(oth.t) - 1)
    ok[ok] &= oth.gap[j[ok]] <= 3.0 * oth.period  # do not interpolate across a dropout
    n = int(ok.sum())
    if n < 3 or n * ref.period < min_overlap_s:
        return -1.0
    jo = j[ok]
    al = (u[ok] - oth.t[jo]) / oth.gap[jo]
    m = len(oth.t)
    w_sum = np.bincount(jo, 1.0 - al, minlength=m) + np.bincount(jo + 1, al, minlength=m)
    w_sq = np.bincount(jo, (1.0 - al) ** 2, minlength=m) + np.bincount(jo + 1, al ** 2, minlength=m)
    w_x = np.bincount(jo, 2.0 * al * (1.0 - al), minlength=m)
    sb = np.bincount(oth.cols, oth.vals * w_sum[oth.rows], minlength=oth.channels)
    sbb = float((oth.vals ** 2 * w_sq[oth.rows]).sum() + (w_x[: len(oth.cross)] * oth.cross).sum())
    # ref side: its non-zeros in the overlapping samples
    sel = ok[ref.rows]
    rows, cols, va = ref.rows[sel], ref.cols[sel], ref.vals[sel]
    jj = j[rows]
    alpha = (u[rows] - oth.t[jj]) / oth.gap[jj]
    b = (1.0 - alpha) * oth.lookup(jj, cols) + alpha * oth.lookup(jj + 1, cols)
    sa = np.bincount(cols, va, minlength=ref.channels)
    cov = float((va * b).sum()) - float((sa * sb).sum()) / n
    var_a = float((va ** 2).sum()) - float((sa ** 2).sum()) / n
    var_b = sbb - float((sb ** 2).sum()) / n
    den = np.sqrt(max(var_a, 0.0) * max(var_b, 0.0))
    return cov / den if den > 0 else -1.0


# ---------------------------------------------------------------------------- search

def _search(ref: _Signal, oth: _Signal, levels: tuple[float, ...], min_overlap: float,
            max_offset_s: float | None, center_s: float | None) -> OffsetResult:
    span_r = ref.t[-1] - ref.t[0]
    span_o = oth.t[-1] - oth.t[0]
    min_overlap_s = min_overlap * min(span_r, span_o)
    # the offsets at which the recordings overlap at all: t_ref = t_oth + tau
    lo = ref.t[0] - oth.t[-1] + min_overlap_s
    hi = ref.t[-1] - oth.t[0] - min_overlap_s
    if center_s is not None and max_offset_s is not None:
        lo, hi = max(lo, center_s - max_offset_s), min(hi, center_s + max_offset_s)
    elif max_offset_s is not None:
        lo, hi = max(lo, -max_offset_s), min(hi, max_offset_s)
    if hi < lo:
        raise ValueError("the two recordings do not overlap in time for any allowed offset")
    # start at the coarsest level that still gives the signals enough bins to be told apart
    usable = [s for s in levels if s <= min(span_r, span_o) / 20.0 and s <= (hi - lo) / 3.0 or s == min(levels)]
    period = max(ref.period, oth.period)
    fine_from = 2.0 * period  # below this, binning is meaningless: interpolate instead
    result = OffsetResult(0.0, -1.0, 1.0)
    best = 0.5 * (lo + hi)
    prev_step = None
    for s in usable:
        if prev_step is None:
            taus = np.arange(lo, hi + s, s)
        else:
            half = 1.5 * prev_step
            taus = np.arange(max(lo, best - half), min(hi, best + half) + s * 0.5, s)
        if len(taus) == 0:
            continue
        if s >= fine_from:
            w = s if prev_step is None else max(s, fine_from)
            cache: dict = {}
            scores = np.array([_score_binned(ref, oth, float(t), w, min_overlap_s, cache) for t in taus])
        else:
            scores = np.array([_score_interp(ref, oth, float(t), min_overlap_s) for t in taus])
        k = int(np.argmax(scores))
        best = float(taus[k])
        if prev_step is None:
            # distinctness: the best score outside the main peak (+-2 steps)
            far = np.abs(taus - best) > 2.5 * s
            second = float(scores[far].max()) if far.any() else -1.0
            result.peak_ratio = float(scores[k] / second) if second > 0 else float("inf")
        result.levels.append((s, best, float(scores[k])))
        result.score = float(scores[k])
        prev_step = s
    # the peak of the correlation is broad (people take ~0.1-1 s to cross a cell) and its
    # top is flat to within noise at 1 ms steps: its centre is best found by a
    # least-squares parabola over the upper part of the peak, +-0.6 scan periods
    if prev_step is not None and prev_step <= 0.01:
        half = float(np.clip(0.6 * period, 0.03, 0.15))
        tt = best + np.linspace(-half, half, 13)
        ss = np.array([_score_interp(ref, oth, float(t), min_overlap_s) for t in tt])
        ok = ss > -1.0
        if ok.sum() >= 7:
            c2, c1, _ = np.polyfit(tt[ok] - best, ss[ok], 2)
            if c2 < 0 and abs(c1 / (2 * c2)) <= half:
                best -= float(c1 / (2 * c2))
                result.levels.append((0.0, best, float(ss[ok].max())))
    result.offset_s = best
    if result.score < 0.1:
        result.warnings.append(f"weak time correlation ({result.score:.2f}): too little shared movement?")
    if result.peak_ratio < 1.15:
        result.warnings.append(f"time offset not distinct (peak ratio {result.peak_ratio:.2f})")
    return result


def foreground_offset(
    fg_ref: Foreground,
    fg_other: Foreground,
    *,
    cell: float = 0.25,
    levels: tuple[float, ...] = LEVELS_S,
    min_overlap: float = 0.3,
    max_offset_s: float | None = None,
    center_s: float | None = None,
    min_cells_warn: int = 20,
) -> OffsetResult:
    """Clock offset (t_ref = t_other + offset) from two sensors' foreground in one frame.

    center_s / max_offset_s restrict the search to center +- max (e.g. a previous estimate).
    """
    a, b, ncells = occupancy(fg_ref, fg_other, cell=cell)
    if ncells == 0:
        raise ValueError("the sensors saw no movement in a shared area: cannot find the time offset")
    base = int(np.asarray(fg_ref.stamps_ns)[0])
    ta = (a[0] - base) / 1e9
    tb = (b[0] - base) / 1e9
    sa = _Signal(ta, a[1], a[2], np.ones(len(a[1])), ncells)
    sb = _Signal(tb, b[1], b[2], np.ones(len(b[1])), ncells)
    res = _search(sa, sb, levels, min_overlap, max_offset_s, center_s)
    res.cells = ncells
    if ncells < min_cells_warn:
        res.warnings.append(f"little shared movement ({ncells} grid cells seen moving by both): the offset "
                            "may be off by tens of ms; record longer or busier")
    return res


def signal_offset(
    t_ref_ns: np.ndarray, v_ref: np.ndarray, t_other_ns: np.ndarray, v_other: np.ndarray,
    *, levels: tuple[float, ...] = LEVELS_S, min_overlap: float = 0.3,
    max_offset_s: float | None = None, center_s: float | None = None,
) -> OffsetResult:
    """Clock offset from two samplings of the same scalar (or vector) signal."""
    base = int(np.asarray(t_ref_ns)[0])
    ta = (np.asarray(t_ref_ns, dtype=np.int64) - base) / 1e9
    tb = (np.asarray(t_other_ns, dtype=np.int64) - base) / 1e9
    return _search(_Signal.dense(ta, v_ref), _Signal.dense(tb, v_other), levels, min_overlap, max_offset_s, center_s)
