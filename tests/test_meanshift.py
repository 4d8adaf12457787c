"""Mean shift: same clusters as scikit-learn and as the plain algorithm; frames batched; people clustering."""

from __future__ import annotations

import math

import numpy as np
import pytest

from peopleflow.algorithms.meanshift import mean_shift
from peopleflow.algorithms.people import ClusterParams, Leg, cluster_legs, group_legs


def busy_frame(seed: int = 0, people: int = 40) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([0, -19], [6, 0], (people, 2))
    legs = np.concatenate([centres + [0.15, 0], centres - [0.15, 0]])
    return np.concatenate([c + rng.normal(0, 0.03, (int(rng.integers(4, 25)), 2)) for c in legs])


def test_same_clusters_as_sklearn():
    sklearn = pytest.importorskip("sklearn.cluster")
    from sklearn.metrics import adjusted_rand_score

    pts = busy_frame(1, 20)
    labels, centres = mean_shift(pts, 0.15)
    ref = sklearn.MeanShift(bandwidth=0.15).fit(pts)
    assert len(centres) == len(ref.cluster_centers_)
    assert adjusted_rand_score(labels, ref.labels_) > 0.99


def test_edge_cases():
    labels, centres = mean_shift(np.zeros((0, 2)), 0.1)
    assert len(labels) == 0 and centres.shape == (0, 2)
    labels, centres = mean_shift(np.array([[1.0, 2.0]]), 0.1)
    assert labels.tolist() == [0] and np.allclose(centres, [[1.0, 2.0]])
    with pytest.raises(ValueError):
        mean_shift(np.zeros((3, 2)), 0.0)


def mean_shift_reference(pts: np.ndarray, h: float, max_iter: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """meanshift's algorithm (every point a seed, flat kernel, modes densest first, then by x
    and y, a mode within h of a kept one merged) written plainly: every seed looks at every point."""
    h2, tol2 = h * h, (h * 1e-3) ** 2
    n = len(pts)
    seeds, counts = np.empty((n, 2)), np.zeros(n)
    for i in range(n):
        x, y = pts[i]
        for _ in range(max_iter):
            near = (pts[:, 0] - x) ** 2 + (pts[:, 1] - y) ** 2 <= h2
            if not near.any():
                break
            nx, ny = pts[near].mean(axis=0)
            counts[i] = near.sum()
            moved = (nx - x) ** 2 + (ny - y) ** 2
            x, y = nx, ny
            if moved < tol2:
                break
        seeds[i] = x, y
    centres: list[np.ndarray] = []
    for i in np.lexsort((seeds[:, 1], seeds[:, 0], -counts)):
        if all(((seeds[i] - c) ** 2).sum() > h2 for c in centres):
            centres.append(seeds[i])
    c = np.array(centres).reshape(-1, 2)
    return np.argmin(((pts[:, None, :] - c[None]) ** 2).sum(axis=2), axis=1), c


def test_busy_frame_clusters_as_if_every_point_were_looked_at():
    """A busy frame (60 people, 1,674 points): the strip search (a seed looks only at the
    points within a bandwidth of it in x), which keeps such a frame to a few ms, loses no
    neighbour: labels and modes are those of the plain algorithm. (How fast is for
    tools/bench_meanshift.py: a test's wall clock measures the machine's load.)"""
    pts = busy_frame(2, 60)
    assert len(pts) > 1500
    labels, centres = mean_shift(pts, 0.15)
    ref_labels, ref_centres = mean_shift_reference(pts, 0.15)
    assert len(centres) == len(ref_centres) > 100
    assert np.array_equal(labels, ref_labels)
    assert np.allclose(centres, ref_centres, rtol=0, atol=1e-9)  # (sums in another order)


def test_two_levels_legs_then_people():
    rng = np.random.default_rng(3)
    # person A: two legs 0.3 m apart; person B alone 3 m away with one visible leg
    pts = np.concatenate([
        [0.0, 0.15] + rng.normal(0, 0.02, (10, 2)), [0.0, -0.15] + rng.normal(0, 0.02, (10, 2)),
        [3.0, 0.0] + rng.normal(0, 0.02, (8, 2)),
    ])
    legs = cluster_legs(pts)
    assert len(legs) == 3
    people = group_legs(legs)
    assert sorted(len(p.legs) for p in people) == [1, 2]
    two = next(p for p in people if len(p.legs) == 2)
    assert abs(two.x) < 0.05 and abs(two.y) < 0.05 and two.score > next(p for p in people if len(p.legs) == 1).score


def test_restricted_to_two_legs_and_guided_by_tracks():
    p = ClusterParams()
    # two people walking side by side 0.6 m apart: four legs in a row
    legs = [Leg(0.0, y, 10, 1.0) for y in (-0.45, -0.15, 0.15, 0.45)]
    people = group_legs(legs, p)
    assert all(len(q.legs) <= 2 for q in people) and len(people) == 2
    # mid-stride legs 0.35 apart along x for each person, people 0.6 m apart in y
    legs = [Leg(-0.17, 0.35, 10, 1.0), Leg(0.17, 0.25, 10, 1.0), Leg(-0.17, -0.25, 10, 1.0), Leg(0.17, -0.35, 10, 1.0)]
    people = group_legs(legs, p, priors=np.array([[0.0, 0.3], [0.0, -0.3]]))
    assert len(people) == 2
    for q in people:
        ys = [y for _, y in q.legs]
        assert len(ys) == 2 and (all(y > 0 for y in ys) or all(y < 0 for y in ys))


def test_frames_clustered_together_come_out_as_each_alone():
    """--fast clusters a batch of frames in one call: a frame's legs and people must not
    depend on which frames shared the call (and must match clustering it on its own)."""
    from peopleflow.algorithms.meanshift import mean_shift_groups
    from peopleflow.algorithms.people import cluster_legs_frames, group_legs_frames

    frames = [busy_frame(seed, people) for seed, people in ((4, 3), (5, 8), (6, 1), (7, 12))]
    frames[2] = frames[2][:0]  # an empty frame in the middle
    group = np.concatenate([np.full(len(f), i) for i, f in enumerate(frames)])
    labels, centres, cgroup = mean_shift_groups(np.concatenate(frames), group, 0.15)
    at = 0
    for i, f in enumerate(frames):
        alone_labels, alone_centres, _ = mean_shift_groups(f, None, 0.15)
        mine = np.flatnonzero(cgroup == i)
        assert np.array_equal(centres[mine], alone_centres)
        if len(f):
            assert np.array_equal(labels[at:at + len(f)] - mine[0], alone_labels)
            assert set(labels[at:at + len(f)].tolist()) <= set(mine.tolist())  # never another frame's centre
        at += len(f)
    # both levels, batched as fusion does, against one frame at a time
    none = [None] * len(frames)
    legs = cluster_legs_frames(frames, none, none, [()] * len(frames))
    people = group_legs_frames(legs)
    for i, f in enumerate(frames):
        alone = group_legs_frames(cluster_legs_frames([f], [None], [None], [()]))[0]
        assert [(q.x, q.y, q.legs) for q in people[i]] == [(q.x, q.y, q.legs) for q in alone]
    assert [len(q) for q in people] == [3, 8, 0, 12]  # every person of the synthetic frames


def test_grouped_mean_shift_agrees_with_sklearn_frame_by_frame():
    """Each group of one call is clustered as scikit-learn clusters that frame alone, in
    whatever order the groups' points come (fusion's are sorted, a caller's need not be)."""
    sklearn = pytest.importorskip("sklearn.cluster")
    from sklearn.metrics import adjusted_rand_score

    from peopleflow.algorithms.meanshift import mean_shift_groups

    frames = [busy_frame(seed, 6) for seed in range(5)]
    group = np.concatenate([np.full(len(f), i) for i, f in enumerate(frames)])
    shuffle = np.random.default_rng(0).permutation(len(group))
    pts = np.concatenate(frames)
    labels, centres, cgroup = mean_shift_groups(pts[shuffle], group[shuffle], 0.15)
    back = np.empty_like(labels)
    back[shuffle] = labels
    at = 0
    for i, f in enumerate(frames):
        ref = sklearn.MeanShift(bandwidth=0.15).fit(f)
        mine = back[at:at + len(f)]
        assert set(mine.tolist()) <= set(np.flatnonzero(cgroup == i).tolist())
        assert np.count_nonzero(cgroup == i) == len(ref.cluster_centers_)
        assert adjusted_rand_score(ref.labels_, mine) == 1.0
        at += len(f)


def test_weights_pull_the_mode():
    # two points within the bandwidth: the mode is their weighted mean
    labels, centres = mean_shift(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.5, weights=np.array([3.0, 1.0]))
    assert labels.tolist() == [0, 0] and np.allclose(centres, [[0.025, 0.0]])


def test_a_mode_of_up_to_eight_legs_gets_the_best_pairing():
    """The restricted split: the most pairs of legs at most a stride apart, then the least
    total leg distance (checked against every pairing, enumerated here)."""
    from peopleflow.algorithms.people import _split_modes

    def best(xy: np.ndarray, max_d: float) -> tuple[int, float]:
        def go(rest: tuple[int, ...]) -> tuple[int, float]:
            if len(rest) < 2:
                return 0, 0.0
            i, others = rest[0], rest[1:]
            top = go(others)
            for j in others:
                d = float(np.hypot(*(xy[i] - xy[j])))
                if d <= max_d:
                    n, c = go(tuple(k for k in others if k != j))
                    if (n + 1, -(c + d)) > (top[0], -top[1]):
                        top = (n + 1, c + d)
            return top

        return go(tuple(range(len(xy))))

    rng = np.random.default_rng(11)
    for m in (3, 4, 5, 6, 7, 8, 11):
        for _ in range(20):
            xy = rng.uniform(0, 1.6, (m, 2))
            a, b = _split_modes(xy, np.zeros(m, dtype=np.int64), 0.85)
            assert sorted(a.tolist() + [j for j in b.tolist() if j >= 0]) == list(range(m))  # each leg once
            pairs = [(i, j) for i, j in zip(a.tolist(), b.tolist(), strict=True) if j >= 0]
            assert all(np.hypot(*(xy[i] - xy[j])) <= 0.85 for i, j in pairs)
            if m <= 8:  # exhaustive up to 8 legs (greedy beyond)
                n, cost = best(xy, 0.85)
                assert len(pairs) == n
                assert sum(float(np.hypot(*(xy[i] - xy[j]))) for i, j in pairs) == pytest.approx(cost)


def test_each_leg_carries_its_width_to_the_person():
    """A leg's width is the extent of its points (a laser sees the chord of the leg's arc);
    the people of two legs carry both widths, in the order of their legs."""
    def arc(cx: float, cy: float, r: float) -> np.ndarray:
        a = np.linspace(math.pi - 1.2, math.pi + 1.2, 9)  # the side facing a sensor at the origin
        return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])

    pts = np.vstack([arc(3.0, 0.15, 0.05), arc(3.0, -0.15, 0.08)])
    legs = sorted(cluster_legs(pts), key=lambda leg: leg.y)
    chord = [2 * r * math.sin(1.2) for r in (0.08, 0.05)]
    assert [leg.width for leg in legs] == pytest.approx(chord, abs=0.01)
    (person,) = group_legs(legs)
    assert sorted(person.leg_widths) == pytest.approx(sorted(chord), abs=0.01)
