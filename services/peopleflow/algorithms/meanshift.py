"""Flat-kernel mean shift for 2-D points (pure), compiled with numba.

Same algorithm as sklearn.cluster.MeanShift (every point a seed, flat kernel of radius
`bandwidth`, modes closer than the bandwidth merged with the densest kept, each point
labelled with its nearest mode), written for the sizes of laser frames: a few dozen to
a few thousand points, re-clustered every 40-100 ms, and under --fast many frames in
one call (`mean_shift_groups`: points of different groups never interact).

Why numba (a JIT compiler, not hand-written C): mean shift is an iteration per seed
over its neighbours. Vectorised numpy has to carry every (seed, point) pair of a frame
through a dozen array operations per iteration, and for the ~50 points of a fused
frame the temporaries and call overheads cost 5x what the arithmetic does. A compiled
loop does only the arithmetic (tools/bench_meanshift.py has the figures). The kernel
is cached on disk (`cache=True`), so a process loads it in a fraction of a second;
`warm_up()` does that before the first frame.

Neighbours: each group's points are sorted by x once, and a seed only looks at the
points of the strip |x - seed x| <= bandwidth (two binary searches). That keeps a busy
frame (1,500 points) to a few ms without a tree.
"""

from __future__ import annotations

import numba
import numpy as np

KERNEL_ARRAY = ("C", "A", "W")  # what the kernels are compiled for: contiguous, aligned, writable


@numba.njit(cache=True, nogil=True)
def _kernel(p, w, starts, h, max_iter, tol):  # pragma: no cover - compiled
    n = p.shape[0]
    h2, tol2 = h * h, tol * tol
    labels = np.zeros(n, dtype=np.int64)
    centres = np.empty((n, 2))
    cgroup = np.empty(n, dtype=np.int64)
    k = 0
    for g in range(len(starts) - 1):
        a, b = starts[g], starts[g + 1]
        m = b - a
        if m == 0:
            continue
        # the group's points by x, for the strip search
        o = np.argsort(p[a:b, 0], kind="mergesort")
        xs, ys, ws = p[a:b, 0][o], p[a:b, 1][o], w[a:b][o]
        seeds = np.empty((m, 2))
        counts = np.zeros(m)
        for i in range(m):
            x, y = p[a + i, 0], p[a + i, 1]
            for _ in range(max_iter):
                lo = np.searchsorted(xs, x - h)
                hi = np.searchsorted(xs, x + h, side="right")
                sw = sx = sy = 0.0
                c = 0
                for j in range(lo, hi):
                    dx, dy = xs[j] - x, ys[j] - y
                    if dx * dx + dy * dy <= h2:
                        sw += ws[j]
                        sx += ws[j] * xs[j]
                        sy += ws[j] * ys[j]
                        c += 1
                if sw <= 0.0:
                    break  # no weight inside: the seed stays where it is
                nx, ny = sx / sw, sy / sw
                counts[i] = c
                moved = (nx - x) ** 2 + (ny - y) ** 2
                x, y = nx, ny
                if moved < tol2:
                    break
            seeds[i, 0], seeds[i, 1] = x, y
        # modes: densest first (then by x, y); a mode within the bandwidth of a kept one goes
        o1 = np.argsort(seeds[:, 1], kind="mergesort")
        o2 = o1[np.argsort(seeds[o1, 0], kind="mergesort")]
        order = o2[np.argsort(-counts[o2], kind="mergesort")]
        k0 = k
        for i in order:
            x, y = seeds[i, 0], seeds[i, 1]
            keep = True
            for c in range(k0, k):
                if (x - centres[c, 0]) ** 2 + (y - centres[c, 1]) ** 2 <= h2:
                    keep = False
                    break
            if keep:
                centres[k, 0], centres[k, 1] = x, y
                cgroup[k] = g
                k += 1
        # each point to the nearest mode of its group
        for j in range(a, b):
            best, bi = np.inf, k0
            for c in range(k0, k):
                d = (p[j, 0] - centres[c, 0]) ** 2 + (p[j, 1] - centres[c, 1]) ** 2
                if d < best:
                    best, bi = d, c
            labels[j] = bi
    return labels, centres[:k].copy(), cgroup[:k].copy()


def mean_shift_groups(
    points: np.ndarray,
    groups: np.ndarray | None,
    bandwidth: float,
    weights: np.ndarray | None = None,
    *,
    max_iter: int = 50,
    tol: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cluster many independent point sets in one call: (labels (N,), centres (K, 2), group of each centre (K,)).

    groups: (N,) ints >= 0, or None for one set; points of different groups never
    interact, so one call clusters the frames of a --fast batch each as if alone. Labels
    index the centres; a group's centres are contiguous, in the order of its groups.
    weights: optional per-point weights (e.g. detector scores) of the mean.
    tol: convergence threshold on the shift (default bandwidth / 1000, as sklearn).
    """
    # one array type into the kernel whatever comes in (read-only buffers, float32, strided):
    # numba compiles the kernel again for each new type, in the middle of a frame
    p = np.require(np.asarray(points, dtype=np.float64).reshape(-1, 2), requirements=KERNEL_ARRAY)
    n = len(p)
    if bandwidth <= 0:
        raise ValueError("bandwidth must be positive")
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    w = np.ones(n) if weights is None else np.require(np.asarray(weights, dtype=np.float64).reshape(n),
                                                      requirements=KERNEL_ARRAY)
    tol = bandwidth * 1e-3 if tol is None else float(tol)
    if groups is None:
        starts = np.array([0, n], dtype=np.int64)
        return _kernel(p, w, starts, float(bandwidth), int(max_iter), tol)
    g = np.asarray(groups, dtype=np.int64).reshape(n)
    if g.min() < 0:
        raise ValueError("groups must be >= 0")
    order = None if (g[1:] >= g[:-1]).all() else np.argsort(g, kind="stable")
    if order is not None:
        p, w, g = p[order], w[order], g[order]
    starts = np.concatenate([[0], np.cumsum(np.bincount(g))]).astype(np.int64)
    labels, centres, cgroup = _kernel(p, w, starts, float(bandwidth), int(max_iter), tol)
    if order is not None:
        back = np.empty_like(labels)
        back[order] = labels
        labels = back
    return labels, centres, cgroup


def mean_shift(
    points: np.ndarray,
    bandwidth: float,
    weights: np.ndarray | None = None,
    *,
    max_iter: int = 50,
    tol: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster one set of points; returns (labels (N,) int, centres (K, 2))."""
    labels, centres, _ = mean_shift_groups(points, None, bandwidth, weights, max_iter=max_iter, tol=tol)
    return labels, centres


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) the kernel now rather than on the first frame."""
    mean_shift(np.zeros((2, 2)), 1.0)
