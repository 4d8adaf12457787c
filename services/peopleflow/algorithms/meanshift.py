"""Vectorised flat-kernel mean shift for 2-D points (pure).

Same algorithm as sklearn.cluster.MeanShift (every point a seed, flat kernel of radius
`bandwidth`, modes closer than the bandwidth merged with the densest kept, each point
labelled with its nearest mode), written for the sizes of one laser frame: a few
hundred to a few thousand points, re-clustered every 40-100 ms.

Why it is fast: a seed only ever averages points within the bandwidth, and starting
from a point it converges to a mode of its own neighbourhood, within about one
bandwidth of where it started. So the candidate (seed, point) pairs are found once
with a k-d tree (pairs closer than `reach * bandwidth`), and every iteration is a few
vectorised operations over that pair list (weighted sums with np.bincount) instead of
a Python loop over seeds and a tree query per seed and iteration. A seed that would
drift farther than (reach - 1) bandwidths is the rare case where this differs from the
exact algorithm; tools/bench_meanshift.py checks the agreement with scikit-learn.

Small inputs (one frame's leg points: ~50; its legs: ~6) take a dense path instead: the
(seed, point) distance matrix of the moving seeds against all points, a matrix product
for the sums, and the mode merging in plain Python. For a few dozen points the pair list,
the k-d trees and np.unique cost more in call overhead than the arithmetic itself.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def mean_shift(
    points: np.ndarray,
    bandwidth: float,
    weights: np.ndarray | None = None,
    *,
    max_iter: int = 50,
    tol: float | None = None,
    reach: float = 2.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster points; returns (labels (N,) int, centres (K, 2)).

    weights: optional per-point weights (e.g. detector scores) of the mean.
    tol: convergence threshold on the shift (default bandwidth / 1000, as sklearn).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = len(p)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    if bandwidth <= 0:
        raise ValueError("bandwidth must be positive")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    tol = bandwidth * 1e-3 if tol is None else tol
    if n <= DENSE_MAX:
        return _mean_shift_dense(p, bandwidth, w, max_iter, tol)
    labels, centres, _ = mean_shift_groups(p, None, bandwidth, w, max_iter=max_iter, tol=tol, reach=reach)
    return labels, centres


DENSE_MAX = 256  # up to this many points the dense path is faster (bench_meanshift.py)


def _mean_shift_dense(p: np.ndarray, bandwidth: float, w: np.ndarray, max_iter: int, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The same iteration over a dense (seeds x points) matrix, for small n.

    Points and seeds are complex numbers so one subtraction and one abs give every
    distance, and one matrix product gives every seed's weight and weighted sum.
    A seed stops once its shift is below tol, as in the pair-list version.
    """
    n = len(p)
    if n <= PY_MAX:
        return _mean_shift_py(p, bandwidth, w, max_iter, tol)
    z = p[:, 0] + 1j * p[:, 1]
    # a REAL matrix product: bool or complex operands leave BLAS for a slow generic loop
    # (23 ms for 233 points once OpenMP/threadpools are loaded, e.g. by scikit-learn)
    w3 = np.column_stack([w, w * p[:, 0], w * p[:, 1]])
    s = z.copy()
    zrow = z[None, :]
    done: list[np.ndarray] = []  # seeds that have converged
    for _ in range(max_iter):
        inside = np.abs(s[:, None] - zrow) <= bandwidth
        sums = inside.astype(np.float64) @ w3
        sw = sums[:, 0]
        mean = sums[:, 1] + 1j * sums[:, 2]
        if not (sw > 0).all():  # a seed with no point left inside stays where it is
            ok = sw > 0
            new = np.where(ok, mean / np.where(ok, sw, 1.0), s)
        else:
            new = mean / sw
        moving = np.abs(new - s) >= tol
        if not moving.all():
            # converged seeds stop (one seed caught in a flat-kernel 2-cycle must not keep
            # every other seed iterating to max_iter)
            done.append(new[~moving])
            new = new[moving]
        if not len(new):
            s = new
            break
        # seeds with the same points inside land on the very same mean and move together from
        # then on: one of them is enough (a leg's seeds collapse within 1-2 iterations)
        s = np.unique(new)
    done.append(s)
    s = np.concatenate(done)
    counts = (np.abs(s[:, None] - zrow) <= bandwidth).sum(axis=1)
    seeds = np.column_stack([s.real, s.imag])
    centres = _merge_modes_small(seeds, counts.astype(np.float64), bandwidth)
    if len(centres) == 1:
        return np.zeros(n, dtype=np.int64), centres
    c = centres[:, 0] + 1j * centres[:, 1]
    return np.abs(z[:, None] - c[None, :]).argmin(axis=1).astype(np.int64), centres


PY_MAX = 12  # up to this many points plain Python beats numpy's per-call overhead


def _mean_shift_py(p: np.ndarray, bandwidth: float, w: np.ndarray, max_iter: int, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean shift of a handful of points (a frame's legs) in plain Python."""
    xs, ys, ws = p[:, 0].tolist(), p[:, 1].tolist(), w.tolist()
    n = len(xs)
    h2, tol2 = bandwidth * bandwidth, tol * tol
    sx, sy = list(xs), list(ys)
    counts = [1.0] * n
    pts = list(zip(xs, ys, ws, strict=True))
    for i in range(n):
        x, y = sx[i], sy[i]
        for _ in range(max_iter):
            a = b = c = 0.0
            k = 0
            for px, py, pw in pts:
                if (px - x) ** 2 + (py - y) ** 2 <= h2:
                    a += pw
                    b += pw * px
                    c += pw * py
                    k += 1
            if a <= 0:
                break
            nx, ny = b / a, c / a
            counts[i] = k
            moved = (nx - x) ** 2 + (ny - y) ** 2
            x, y = nx, ny
            if moved < tol2:
                break
        sx[i], sy[i] = x, y
    seeds = np.column_stack([sx, sy])
    centres = _merge_modes_small(seeds, np.asarray(counts, dtype=np.float64), bandwidth)
    labels = [0] * n
    if len(centres) > 1:
        cl = centres.tolist()
        for j in range(n):
            labels[j] = min(range(len(cl)), key=lambda k: (xs[j] - cl[k][0]) ** 2 + (ys[j] - cl[k][1]) ** 2)
    return np.asarray(labels, dtype=np.int64), centres


def _merge_modes_small(modes: np.ndarray, counts: np.ndarray, bandwidth: float) -> np.ndarray:
    """_merge_modes in plain Python (same result) for a few dozen modes."""
    kk = np.round(modes / (bandwidth * 1e-2)).astype(np.int64)  # as the vectorised version
    first: dict[tuple[int, int], int] = {}
    best: dict[tuple[int, int], float] = {}
    cs = counts.tolist()
    for i, key in enumerate(zip(kk[:, 0].tolist(), kk[:, 1].tolist(), strict=True)):
        c = cs[i]
        if key in first:
            if c > best[key]:
                best[key] = c
        else:
            first[key] = i
            best[key] = c
    ml = modes.tolist()
    uniq = [(-best[k], ml[i][0], ml[i][1]) for k, i in first.items()]
    uniq.sort()  # densest first, then by x, y (as np.lexsort there)
    h2 = bandwidth * bandwidth
    kept: list[tuple[float, float]] = []
    for _c, x, y in uniq:
        # a mode within the bandwidth of a denser KEPT one goes (greedy, as _merge_modes)
        if all((x - a) ** 2 + (y - b) ** 2 > h2 for a, b in kept):
            kept.append((x, y))
    return np.array(kept, dtype=np.float64)


def _merge_modes(modes: np.ndarray, counts: np.ndarray, groups: np.ndarray, bandwidth: float, far: float) -> tuple[np.ndarray, np.ndarray]:
    """Per group, keep the densest modes; drop any mode within the bandwidth of a kept one (as sklearn)."""
    # seeds that met at one mode agree to within tol: collapse them first (densest kept)
    k = np.round(modes / (bandwidth * 1e-2)).astype(np.int64)
    o = np.lexsort((-counts, k[:, 1], k[:, 0], groups))
    ko, go = k[o], groups[o]
    first = np.ones(len(o), dtype=bool)
    first[1:] = (go[1:] != go[:-1]) | (ko[1:, 0] != ko[:-1, 0]) | (ko[1:, 1] != ko[:-1, 1])
    sel = o[first]  # per spot: its densest seed (the first of the spot in this order)
    uniq, ugroup, ucount = modes[sel], groups[sel], counts[sel]
    order = np.lexsort((uniq[:, 1], uniq[:, 0], -ucount, ugroup))  # per group: densest, then x, y
    uniq, ugroup = uniq[order], ugroup[order]
    if len(uniq) == 1:
        return uniq, ugroup
    # greedy over the few modes that have a neighbour: a pair (i < j: i the denser) is taken
    # in order of i, when i's own fate is settled
    close = _tree(np.column_stack([uniq, ugroup * far])).query_pairs(bandwidth, output_type="ndarray")
    keep = np.ones(len(uniq), dtype=bool)
    if len(close):
        close = close[np.lexsort((close[:, 1], close[:, 0]))]
        for i, j in close.tolist():
            if keep[i]:
                keep[j] = False
    return uniq[keep], ugroup[keep]


def _tree(points: np.ndarray) -> cKDTree:
    # built once, queried once: the sliding-midpoint tree builds faster than the balanced one
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def mean_shift_groups(
    points: np.ndarray,
    groups: np.ndarray | None,
    bandwidth: float,
    weights: np.ndarray | None = None,
    *,
    max_iter: int = 50,
    tol: float | None = None,
    reach: float = 2.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cluster many independent point sets in one call: (labels (N,), centres (K, 2), group of each centre (K,)).

    groups: (N,) ints; points of different groups never interact, so one call clusters
    the frames of a --fast batch each as if alone (and a frame's result does not depend
    on which frames shared its call). The candidate pairs come from one k-d tree over
    (x, y, group * far): the third axis only keeps groups apart, every mean is computed
    from the points' own coordinates. Seeds that land on the same spot (within tol) move
    together from then on, so all but one of them stop: a leg's seeds collapse within a
    few iterations and the work shrinks with them.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = len(p)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    if bandwidth <= 0:
        raise ValueError("bandwidth must be positive")
    g = np.zeros(n, dtype=np.int64) if groups is None else np.asarray(groups, dtype=np.int64).reshape(n)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    tol = bandwidth * 1e-3 if tol is None else tol
    far = 10.0 * (float(np.ptp(p, axis=0).max()) + reach * bandwidth) + 1.0
    q = np.column_stack([p, g * far])
    pairs = _tree(q).query_pairs(reach * bandwidth, output_type="ndarray")
    # both directions plus each point with itself: (seed i, point j), by seed then point so
    # that every seed sums its points in the same order whatever else is in the call
    key = np.concatenate([pairs[:, 0] * n + pairs[:, 1], pairs[:, 1] * n + pairs[:, 0], np.arange(n) * (n + 1)])
    key.sort()
    s, pj = np.divmod(key, n)
    x, y, ww = p[pj, 0], p[pj, 1], w[pj]
    seeds = p.copy()
    h2, tol2 = bandwidth * bandwidth, tol * tol
    active = np.ones(n, dtype=bool)  # still moving
    alive = np.ones(n, dtype=bool)  # not a duplicate of another seed
    counts = np.ones(n)
    for _ in range(max_iter):
        # keep only the pairs of seeds still moving
        sel = active[s]
        if not sel.all():
            s, x, y, ww = s[sel], x[sel], y[sel], ww[sel]
        dx = x - seeds[s, 0]
        dy = y - seeds[s, 1]
        inside = (dx * dx + dy * dy) <= h2
        wi = ww * inside
        sw = np.bincount(s, wi, minlength=n)
        mx = np.bincount(s, wi * x, minlength=n)
        my = np.bincount(s, wi * y, minlength=n)
        idx = np.flatnonzero(active & (sw > 0))
        nx, ny = mx[idx] / sw[idx], my[idx] / sw[idx]
        shift2 = (nx - seeds[idx, 0]) ** 2 + (ny - seeds[idx, 1]) ** 2
        seeds[idx, 0], seeds[idx, 1] = nx, ny
        counts[idx] = np.bincount(s, inside, minlength=n)[idx]
        active[idx[shift2 < tol2]] = False
        active[sw <= 0] = False
        moving = np.flatnonzero(active)
        if len(moving) == 0:
            break
        # seeds on the same spot: the first (lowest index) goes on for all of them
        kx = np.round(seeds[moving, 0] / tol).astype(np.int64)
        ky = np.round(seeds[moving, 1] / tol).astype(np.int64)
        o = np.lexsort((moving, ky, kx, g[moving]))
        km, kx, ky = g[moving][o], kx[o], ky[o]
        dup = (km[1:] == km[:-1]) & (kx[1:] == kx[:-1]) & (ky[1:] == ky[:-1])
        if dup.any():
            gone = moving[o][1:][dup]
            active[gone] = False
            alive[gone] = False
    keep = np.flatnonzero(alive)
    centres, cgroup = _merge_modes(seeds[keep], counts[keep], g[keep], bandwidth, far)
    labels = np.zeros(n, dtype=np.int64)
    if len(centres) > 1:
        # nearest centre of the point's own group; almost always within reach (a bounded
        # search is cheaper), the rare point beyond it gets an unbounded one
        tree = _tree(np.column_stack([centres, cgroup * far]))
        d, labels = tree.query(q, distance_upper_bound=reach * bandwidth)
        lost = np.flatnonzero(~np.isfinite(d))
        if len(lost):
            labels[lost] = tree.query(q[lost])[1]
    return labels.astype(np.int64), centres, cgroup
