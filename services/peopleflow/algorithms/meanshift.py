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
