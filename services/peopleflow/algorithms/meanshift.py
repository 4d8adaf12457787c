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
    tree = cKDTree(p)
    pairs = tree.query_pairs(reach * bandwidth, output_type="ndarray")
    # both directions plus each point with itself: (seed i, point j)
    si = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    pj = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    order = np.argsort(si, kind="stable")
    si, pj = si[order], pj[order]
    pw = w[pj]
    px, py = p[pj, 0], p[pj, 1]
    seeds = p.copy()
    h2 = bandwidth * bandwidth
    active = np.ones(n, dtype=bool)
    counts = np.ones(n)
    s, x, y, ww = si, px, py, pw
    for _ in range(max_iter):
        # keep only the pairs of seeds still moving: the work shrinks as seeds converge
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
        new = np.column_stack([mx[idx] / sw[idx], my[idx] / sw[idx]])
        shift = np.hypot(*(new - seeds[idx]).T)
        seeds[idx] = new
        counts[idx] = np.bincount(s, inside.astype(np.float64), minlength=n)[idx]
        done = idx[shift < tol]
        active[done] = False
        active[sw <= 0] = False
        if not active.any():
            break
    centres = _merge_modes(seeds, counts, bandwidth)
    labels = cKDTree(centres).query(p)[1]
    return labels.astype(np.int64), centres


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


def _merge_modes(modes: np.ndarray, counts: np.ndarray, bandwidth: float) -> np.ndarray:
    """Keep the densest modes; drop any mode within the bandwidth of a kept one (as sklearn)."""
    # seeds that met at one mode agree to within tol: collapse them first
    key = np.round(modes / (bandwidth * 1e-2)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    uniq = modes[first]
    ucount = np.zeros(len(uniq))
    np.maximum.at(ucount, inv.ravel(), counts)
    order = np.lexsort((uniq[:, 1], uniq[:, 0], -ucount))
    uniq = uniq[order]
    if len(uniq) == 1:
        return uniq
    tree = cKDTree(uniq)
    neigh = tree.query_ball_point(uniq, bandwidth)
    keep = np.ones(len(uniq), dtype=bool)
    for i in range(len(uniq)):
        if keep[i]:
            for j in neigh[i]:
                if j > i:
                    keep[j] = False
    return uniq[keep]
