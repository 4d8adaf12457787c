"""2D rigid alignment of point sets: global search + trimmed point-to-line ICP.

Pure module: arrays in, arrays out.

A pose is (x, y, yaw): it maps a point p of the moving set to R(yaw) p + (x, y) in the
reference set's frame. `align(ref, mov)` needs no initial guess:

1. Global search: both sets are rasterised; for every yaw on a coarse grid the moving
   set's grid is cross-correlated (FFT) with a smoothed distance score of the reference
   grid, which scores every translation at once. The best distinct (yaw, x, y) peaks are
   candidates.
2. Each candidate is refined by trimmed ICP with a point-to-line error (the reference's
   local line normals), rejecting the worst `1 - keep` share of correspondences.
3. The kept share is tuned for the best candidate by differential evolution (the
   crossroads paper's genetic search) on the trimmed-ICP objective
   psi(keep) = mse(keep) / keep ** 3 (Chetverikov's TrICP), then ICP is run with it.

The fit is reported with RMSE, the overlap share and warnings when another distinct
pose fits about as well (symmetric rooms) or the overlap is small.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import fft as sfft
from scipy.ndimage import distance_transform_edt, maximum_filter
from scipy.optimize import differential_evolution
from scipy.spatial import cKDTree

Pose = tuple[float, float, float]


# ---------------------------------------------------------------------------- pose algebra

def wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return float(math.atan2(math.sin(a), math.cos(a)))


def transform(points: np.ndarray, pose: Pose) -> np.ndarray:
    """Apply pose to (N, 2) points."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    p = np.asarray(points, dtype=np.float64)
    return np.column_stack([c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y])


def compose(a: Pose, b: Pose) -> Pose:
    """a after b: transform(p, compose(a, b)) == transform(transform(p, b), a)."""
    ax, ay, at = a
    bx, by, bt = b
    c, s = math.cos(at), math.sin(at)
    return (ax + c * bx - s * by, ay + s * bx + c * by, wrap(at + bt))


def invert(a: Pose) -> Pose:
    x, y, th = a
    c, s = math.cos(th), math.sin(th)
    return (-(c * x + s * y), -(-s * x + c * y), wrap(-th))


def pose_distance(a: Pose, b: Pose) -> tuple[float, float]:
    """(translation distance m, |yaw difference| rad)."""
    return math.hypot(a[0] - b[0], a[1] - b[1]), abs(wrap(a[2] - b[2]))


# ---------------------------------------------------------------------------- helpers

def voxel_downsample(points: np.ndarray, cell: float) -> np.ndarray:
    """One point (the centroid) per occupied cell: even density for scoring."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0 or cell <= 0:
        return p
    keys = np.floor(p / cell).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = np.zeros((len(counts), 2))
    np.add.at(out, inv, p)
    return out / counts[:, None]


def line_normals(points: np.ndarray, tree: cKDTree | None = None, k: int = 7, radius: float = 0.5
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of the local line through each point's neighbours, and a 0..1 line quality.

    Quality is 1 - lambda_min / lambda_max of the neighbourhood scatter: ~1 on a wall,
    ~0 on a corner or an isolated point (whose normal means nothing).
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 3:
        return np.tile([1.0, 0.0], (n, 1)), np.zeros(n)
    tree = tree or cKDTree(p)
    kk = min(k, n)
    d, idx = tree.query(p, k=kk)
    nb = p[idx]  # (n, k, 2)
    valid = d <= radius
    w = valid.astype(np.float64)
    cnt = w.sum(axis=1, keepdims=True)
    mu = (nb * w[..., None]).sum(axis=1) / np.maximum(cnt, 1)
    q = (nb - mu[:, None, :]) * w[..., None]
    sxx = (q[..., 0] ** 2).sum(axis=1)
    syy = (q[..., 1] ** 2).sum(axis=1)
    sxy = (q[..., 0] * q[..., 1]).sum(axis=1)
    # closed-form eigen decomposition of the 2x2 scatter
    tr = sxx + syy
    det = sxx * syy - sxy ** 2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0))
    lmax = tr / 2 + disc
    lmin = tr / 2 - disc
    # line direction = eigenvector of lmax; normal = perpendicular
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    normals = np.column_stack([-np.sin(ang), np.cos(ang)])
    quality = np.where((cnt[:, 0] >= 3) & (lmax > 1e-12), 1.0 - lmin / np.maximum(lmax, 1e-12), 0.0)
    return normals, quality


# ---------------------------------------------------------------------------- reference

@dataclass
class Reference:
    """A reference point set prepared once for many ICP runs."""

    points: np.ndarray
    tree: cKDTree
    normals: np.ndarray
    quality: np.ndarray

    @classmethod
    def of(cls, points: np.ndarray) -> Reference:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        p = p[np.isfinite(p).all(axis=1)]
        if len(p) < 3:
            raise ValueError(f"reference point set too small ({len(p)} points)")
        tree = cKDTree(p)
        normals, quality = line_normals(p, tree)
        return cls(p, tree, normals, quality)


# ---------------------------------------------------------------------------- trimmed ICP

@dataclass
class IcpRun:
    pose: Pose
    rmse: float  # point-to-line RMSE of the kept correspondences
    iterations: int
    kept: int


def trimmed_icp(
    ref: Reference,
    mov: np.ndarray,
    init: Pose,
    keep: float = 0.8,
    *,
    max_iter: int = 60,
    max_dist: float = 1.5,
    tol: float = 1e-6,
    mov_normals: tuple[np.ndarray, np.ndarray] | None = None,
    max_normal_deg: float = 25.0,
) -> IcpRun:
    """Trimmed point-to-line ICP of `mov` onto `ref` starting at `init`.

    Per iteration, each moving point's nearest reference point is its correspondence;
    the `keep` share with the smallest distances is used, the rest rejected. The error of
    a correspondence is the distance to the reference point's local line (where the line
    is well defined; the plain distance on corners), solved linearised for the increment.
    With `mov_normals` (normals, quality of the moving points, see line_normals) a pair
    of wall points whose walls differ in direction by more than max_normal_deg is no
    correspondence at all: with little overlap, such pairs would otherwise drag the pose.
    """
    mov = np.asarray(mov, dtype=np.float64)
    pose = (float(init[0]), float(init[1]), wrap(float(init[2])))
    n_keep = max(3, int(round(keep * len(mov))))
    rmse = float("inf")
    it = 0
    kept = 0
    cos_max = math.cos(math.radians(max_normal_deg))

    def compatible(idx_: np.ndarray, ok_: np.ndarray, yaw: float) -> np.ndarray:
        if mov_normals is None:
            return ok_
        nm, qm = mov_normals
        j = np.nonzero(ok_)[0]
        c, s_ = math.cos(yaw), math.sin(yaw)
        rx = c * nm[j, 0] - s_ * nm[j, 1]
        ry = s_ * nm[j, 0] + c * nm[j, 1]
        k = idx_[j]
        dot = np.abs(rx * ref.normals[k, 0] + ry * ref.normals[k, 1])
        bad = (qm[j] > 0.6) & (ref.quality[k] > 0.6) & (dot < cos_max)
        out = ok_.copy()
        out[j[bad]] = False
        return out

    for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        q = transform(mov, pose)
        d, idx = ref.tree.query(q, distance_upper_bound=max_dist)
        ok = compatible(idx, np.isfinite(d), pose[2])
        if ok.sum() < 3:
            break
        cand = np.nonzero(ok)[0]
        if len(cand) > n_keep:
            cand = cand[np.argpartition(d[cand], n_keep - 1)[:n_keep]]
        kept = len(cand)
        qs = q[cand]
        a = ref.points[idx[cand]]
        nrm = ref.normals[idx[cand]]
        good = ref.quality[idx[cand]] > 0.6
        diff = qs - a
        # point-to-line rows (good normals) + point-to-point rows (corners / isolated),
        # plus a weak tangential term so a lone corridor does not slide freely
        rows, rhs = [], []
        perp = np.column_stack([-qs[:, 1], qs[:, 0]])  # d(q)/d(theta)
        g = good
        if g.any():
            n_ = nrm[g]
            rows.append(np.column_stack([n_[:, 0], n_[:, 1], (n_ * perp[g]).sum(axis=1)]))
            rhs.append(-(n_ * diff[g]).sum(axis=1))
            t_ = np.column_stack([-n_[:, 1], n_[:, 0]]) * 0.05
            rows.append(np.column_stack([t_[:, 0], t_[:, 1], (t_ * perp[g]).sum(axis=1)]))
            rhs.append(-(t_ * diff[g]).sum(axis=1))
        b = ~g
        if b.any():
            rows.append(np.column_stack([np.ones(b.sum()), np.zeros(b.sum()), perp[b, 0]]))
            rhs.append(-diff[b, 0])
            rows.append(np.column_stack([np.zeros(b.sum()), np.ones(b.sum()), perp[b, 1]]))
            rhs.append(-diff[b, 1])
        A = np.vstack(rows)
        y = np.concatenate(rhs)
        res_line = np.where(good, np.abs((nrm * diff).sum(axis=1)), np.hypot(diff[:, 0], diff[:, 1]))
        rmse = float(np.sqrt(np.mean(res_line ** 2)))
        try:
            delta, *_ = np.linalg.lstsq(A, y, rcond=None)
        except np.linalg.LinAlgError:
            break
        dx, dy, dth = (float(v) for v in delta)
        pose = compose((dx, dy, dth), pose)
        if abs(dx) < tol and abs(dy) < tol and abs(dth) < tol * 0.1:
            break
    # final residual at the final pose
    q = transform(mov, pose)
    d, idx = ref.tree.query(q, distance_upper_bound=max_dist)
    ok = np.nonzero(compatible(idx, np.isfinite(d), pose[2]))[0]
    if len(ok) >= 3:
        if len(ok) > n_keep:
            ok = ok[np.argpartition(d[ok], n_keep - 1)[:n_keep]]
        diff = q[ok] - ref.points[idx[ok]]
        nrm = ref.normals[idx[ok]]
        good = ref.quality[idx[ok]] > 0.6
        res = np.where(good, np.abs((nrm * diff).sum(axis=1)), np.hypot(diff[:, 0], diff[:, 1]))
        rmse = float(np.sqrt(np.mean(res ** 2)))
        kept = len(ok)
    return IcpRun(pose, rmse, it, kept)


def overlap_fraction(ref: Reference, mov: np.ndarray, pose: Pose, inlier_m: float = 0.10) -> float:
    """Share of moving points that land within inlier_m of a reference point."""
    if len(mov) == 0:
        return 0.0
    d, _ = ref.tree.query(transform(mov, pose), distance_upper_bound=inlier_m)
    return float(np.isfinite(d).mean())


def tune_keep(
    ref: Reference, mov: np.ndarray, init: Pose, *, bounds: tuple[float, float] = (0.05, 1.0),
    lam: float = 2.0, seed: int = 0, maxiter: int = 12, popsize: int = 8,
    mov_normals: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, IcpRun]:
    """Kept share of correspondences chosen by differential evolution on
    psi = trimmed MSE / keep ** (1 + lam) (TrICP)."""
    cache: dict[int, IcpRun] = {}

    def run(keep: float) -> IcpRun:
        key = int(round(keep * 200))  # 0.5 % steps: ICP is deterministic, reuse runs
        if key not in cache:
            cache[key] = trimmed_icp(ref, mov, init, key / 200.0, mov_normals=mov_normals)
        return cache[key]

    def psi(v: np.ndarray) -> float:
        # Chetverikov's TrICP objective: trimmed MSE / keep ** (1 + lambda); the floor
        # (1 mm^2) keeps noise-free synthetic data from rewarding ever smaller trims
        # the share actually kept: max_dist and the normal check may leave fewer than asked
        r = run(float(v[0]))
        f = max(min(float(v[0]), r.kept / max(len(mov), 1)), 1e-3)
        return (r.rmse ** 2 + 1e-6) / (f ** (1.0 + lam))

    # an even first population over the whole range: psi has a cliff where the trim starts
    # to take in non-overlapping points, and a random start can miss the narrow side of it
    pop = np.linspace(bounds[0], bounds[1], max(5, popsize * 2)).reshape(-1, 1)
    res = differential_evolution(psi, [bounds], seed=seed, maxiter=maxiter, tol=1e-3, polish=False,
                                 init=pop)
    keep = int(round(float(res.x[0]) * 200)) / 200.0
    return keep, run(keep)


# ---------------------------------------------------------------------------- global search

@dataclass
class Candidate:
    pose: Pose
    score: float


def global_candidates(
    ref_points: np.ndarray,
    mov_points: np.ndarray,
    *,
    cell: float = 0.2,
    yaw_step_deg: float = 2.0,
    top_k: int = 6,
    sigma_cells: float = 1.0,
    max_cells: int = 700,
    per_yaw_peaks: int = 8,
) -> list[Candidate]:
    """Best distinct poses from an exhaustive yaw x translation correlation search."""
    ref = voxel_downsample(ref_points, cell)
    mov = voxel_downsample(mov_points, cell)
    lo = ref.min(axis=0) - 2 * cell
    hi = ref.max(axis=0) + 2 * cell
    ext = hi - lo
    cell = max(cell, float(ext.max()) / max_cells)
    shape_r = np.ceil(ext / cell).astype(int) + 1
    occ = np.zeros(shape_r, dtype=bool)
    ij = np.floor((ref - lo) / cell).astype(int)
    occ[ij[:, 0], ij[:, 1]] = True
    dist = distance_transform_edt(~occ)
    score_map = np.exp(-0.5 * (dist / sigma_cells) ** 2)
    # moving grid: a square around the moving origin big enough for every rotation
    rad = float(np.hypot(mov[:, 0], mov[:, 1]).max()) + 2 * cell
    m = int(np.ceil(2 * rad / cell)) + 1
    full = (shape_r[0] + m - 1, shape_r[1] + m - 1)
    fshape = (sfft.next_fast_len(full[0], real=True), sfft.next_fast_len(full[1], real=True))
    S = sfft.rfft2(score_map, fshape)
    yaws = np.deg2rad(np.arange(-180.0, 180.0, yaw_step_deg))
    per_yaw: list[Candidate] = []
    nms = max(3, int(round(1.0 / cell)) | 1)
    for th in yaws:
        c, s = math.cos(th), math.sin(th)
        rx = c * mov[:, 0] - s * mov[:, 1]
        ry = s * mov[:, 0] + c * mov[:, 1]
        gi = np.floor((rx + rad) / cell).astype(int)
        gj = np.floor((ry + rad) / cell).astype(int)
        # flipped grid so that the convolution below is a correlation
        M = np.zeros(fshape)
        np.add.at(M, (m - 1 - gi, m - 1 - gj), 1.0)
        C = sfft.irfft2(S * sfft.rfft2(M), fshape)[: full[0], : full[1]]
        # several peaks per yaw: a long hall has a true and a shifted fit at the same yaw
        peaks = (C == maximum_filter(C, size=nms)) & (C > 0.25 * C.max())
        pk = np.flatnonzero(peaks)
        pk = pk[np.argsort(-C.ravel()[pk])[:per_yaw_peaks]]
        for k in pk:
            ki, kj = divmod(int(k), full[1])
            # shift s = k - (m - 1); a moving point at grid cell g has coordinate g*cell - rad
            tx = lo[0] + (ki - (m - 1)) * cell + rad
            ty = lo[1] + (kj - (m - 1)) * cell + rad
            per_yaw.append(Candidate((float(tx), float(ty), wrap(float(th))), float(C[ki, kj]) / len(mov)))
    per_yaw.sort(key=lambda c_: -c_.score)
    chosen: list[Candidate] = []
    for cnd in per_yaw:
        if all(pose_distance(cnd.pose, o.pose)[0] > 1.0 or pose_distance(cnd.pose, o.pose)[1] > math.radians(8)
               for o in chosen):
            chosen.append(cnd)
        if len(chosen) >= top_k:
            break
    return chosen


# ---------------------------------------------------------------------------- visibility

@dataclass
class View:
    """What a sensor saw from its own origin: range per beam (NaN = nothing / unknown).

    Lets a candidate pose be rejected when it puts the other sensor's surfaces where
    this sensor looks straight through (free space): the cue that tells a symmetric
    room's mirror solutions from the true one.
    """

    angle_min: float
    angle_increment: float
    ranges: np.ndarray

    def conflicts(self, points: np.ndarray, normals: np.ndarray | None = None, margin: float = 0.3,
                  min_incidence: float = 0.25) -> np.ndarray:
        """Mask of points (in this sensor's frame) that lie in its observed free space.

        With the points' surface normals, points on surfaces this sensor would see at a
        grazing angle (|cos incidence| < min_incidence) are never counted: such returns
        drop out or scatter, so the sensor "seeing past" them proves nothing.
        """
        p = np.asarray(points, dtype=np.float64)
        rho = np.hypot(p[:, 0], p[:, 1])
        f = (np.arctan2(p[:, 1], p[:, 0]) - self.angle_min) / self.angle_increment
        i0 = np.floor(f).astype(np.int64)
        n = len(self.ranges)
        # the nearest of the beams around the bearing must see past the point: at grazing
        # incidence neighbouring beams differ a lot and one of them alone proves nothing
        seen = np.full(len(p), np.inf)
        for d in (-1, 0, 1, 2):
            i = i0 + d
            inside = (i >= 0) & (i < n)
            r = np.full(len(p), np.nan)
            r[inside] = self.ranges[i[inside]]
            seen = np.fmin(seen, r)
        with np.errstate(invalid="ignore"):
            out = np.isfinite(seen) & (seen > rho + np.maximum(margin, 0.05 * rho))
        if normals is not None:
            cos_inc = np.abs((normals * p).sum(axis=1)) / np.maximum(rho, 1e-9)
            out &= cos_inc >= min_incidence
        return out


def _rotate(v: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]])


def pose_score(ref: Reference, mov: np.ndarray, pose: Pose, ref_view: View | None, mov_view: View | None,
               inlier_m: float = 0.10, mov_normals: np.ndarray | None = None) -> tuple[float, float, float]:
    """(score, overlap, conflict): overlap share minus the shares of points seen through."""
    ov = overlap_fraction(ref, mov, pose, inlier_m)
    conflict = 0.0
    if ref_view is not None:
        nm = None if mov_normals is None else _rotate(mov_normals, pose[2])
        conflict += float(ref_view.conflicts(transform(mov, pose), nm).mean())
    if mov_view is not None:
        inv = invert(pose)
        conflict += float(mov_view.conflicts(transform(ref.points, inv), _rotate(ref.normals, inv[2])).mean())
    return ov - 2.0 * conflict, ov, conflict


# ---------------------------------------------------------------------------- the whole thing

@dataclass
class AlignResult:
    pose: Pose
    rmse: float
    overlap: float
    keep: float
    iterations: int
    conflict: float = 0.0  # share of points the other sensor looks through (should be ~0)
    warnings: list[str] = field(default_factory=list)
    alternatives: list[tuple[Pose, float]] = field(default_factory=list)  # (pose, score) of others


def refine(ref: Reference, mov: np.ndarray, start: Pose, keep: float = 0.15, cell: float = 0.2,
           mov_normals: tuple[np.ndarray, np.ndarray] | None = None) -> IcpRun:
    """Pull a coarse pose in: a strong trim first (partial overlap), then tighter gates."""
    r = trimmed_icp(ref, mov, start, keep=keep, max_dist=max(5 * cell, 1.0), mov_normals=mov_normals)
    r = trimmed_icp(ref, mov, r.pose, keep=keep, max_dist=0.3, mov_normals=mov_normals)
    return r


def align(
    ref_points: np.ndarray,
    mov_points: np.ndarray,
    init: Pose | None = None,
    *,
    ref_view: View | None = None,
    mov_view: View | None = None,
    seed: int = 0,
    tune: bool = True,
    keep: float = 0.15,
    inlier_m: float = 0.10,
    min_overlap: float = 0.15,
    ambiguity_ratio: float = 0.9,
    cell: float = 0.2,
    yaw_step_deg: float = 2.0,
    top_k: int = 16,
    search_near_init: bool = True,
    near_init_m: float = 3.0,
    near_init_deg: float = 45.0,
) -> AlignResult:
    """Pose of the moving set in the reference frame (both sets in their sensors' frames).

    No initial guess needed; `init`, when given, is a starting point together with the
    global search's candidates within near_init_m / near_init_deg of it (none with
    search_near_init=False).
    ref_view / mov_view (each sensor's own polar view) enable the free-space check that
    rejects mirror solutions.
    """
    ref = Reference.of(ref_points)
    mov = np.asarray(mov_points, dtype=np.float64).reshape(-1, 2)
    mov = mov[np.isfinite(mov).all(axis=1)]
    if len(mov) < 3:
        raise ValueError(f"moving point set too small ({len(mov)} points)")
    if init is not None:
        guess = (float(init[0]), float(init[1]), float(init[2]))
        starts = [Candidate(guess, 0.0)]
        if search_near_init:
            # a rough guess (a hand-measured pose) may be out of ICP's reach: the global
            # search's candidates near it join in, the far ones (mirror poses) do not
            for c in global_candidates(ref.points, mov, cell=cell, yaw_step_deg=yaw_step_deg, top_k=top_k):
                dt, dy = pose_distance(c.pose, guess)
                if dt <= near_init_m and dy <= math.radians(near_init_deg):
                    starts.append(c)
    else:
        starts = global_candidates(ref.points, mov, cell=cell, yaw_step_deg=yaw_step_deg, top_k=top_k)
    mov_normals, mov_quality = line_normals(mov)
    mn = (mov_normals, mov_quality)
    refined: list[tuple[IcpRun, float, float, float]] = []
    for cnd in starts:
        r = refine(ref, mov, cnd.pose, keep=keep, cell=cell, mov_normals=mn)
        refined.append((r, *pose_score(ref, mov, r.pose, ref_view, mov_view, inlier_m, mov_normals)))
    # best: the pose most of the moving set agrees with and nothing contradicts; a pose
    # that puts surfaces where the other sensor looks through is out whenever a
    # consistent one exists (a true pose has next to no such points)
    consistent = [t for t in refined if t[3] <= 0.05 and t[2] >= 0.05]
    if consistent:
        refined = consistent + [t for t in refined if not (t[3] <= 0.05 and t[2] >= 0.05)]
        refined[: len(consistent)] = sorted(consistent, key=lambda t: (-round(t[1], 3), t[0].rmse))
    else:
        refined.sort(key=lambda t: (-round(t[1], 3), t[0].rmse))
    best, best_score, _, _ = refined[0]
    warnings: list[str] = []
    alternatives: list[tuple[Pose, float]] = []
    for r, sc, _, cf in refined[1:]:
        if consistent and (cf > 0.05):
            continue
        dt, dy = pose_distance(r.pose, best.pose)
        if (dt > 0.3 or dy > math.radians(5)) and all(
                pose_distance(r.pose, a[0])[0] > 0.3 or pose_distance(r.pose, a[0])[1] > math.radians(5)
                for a in alternatives):
            alternatives.append((r.pose, sc))
    if alternatives and best_score > 0:
        alt_pose, alt_sc = alternatives[0]
        if alt_sc >= ambiguity_ratio * best_score:
            warnings.append(
                f"ambiguous: another pose (x={alt_pose[0]:.2f}, y={alt_pose[1]:.2f}, "
                f"yaw={math.degrees(alt_pose[2]):.1f} deg) fits almost as well "
                f"(score {alt_sc:.2f} vs {best_score:.2f}); symmetric scene? give an initial pose")
    k = keep
    if tune:
        k, best = tune_keep(ref, mov, best.pose, seed=seed, mov_normals=mn)
        best = trimmed_icp(ref, mov, best.pose, keep=k, max_dist=0.3, mov_normals=mn)
    _, ov, conflict = pose_score(ref, mov, best.pose, ref_view, mov_view, inlier_m, mov_normals)
    if ov < min_overlap:
        warnings.append(f"small overlap: only {ov:.0%} of the points match the reference")
    if conflict > 0.05:
        warnings.append(f"{conflict:.0%} of the points lie where the other sensor sees free space")
    return AlignResult(best.pose, best.rmse, ov, k, best.iterations, conflict, warnings, alternatives)
