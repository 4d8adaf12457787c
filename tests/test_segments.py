"""Segment leg detector (mobile sensors): jump-distance segments, leg filter, pairing."""

from __future__ import annotations

import numpy as np

from peopleflow.algorithms.detectors import SegmentDetector
from peopleflow.algorithms.segments import pair_legs, segment

N = 721
ANGLES = np.radians(np.linspace(-90, 90, N))


def ray_circles(circles: list[tuple[float, float, float]], wall_x: float = 4.0) -> np.ndarray:
    """Ranges of a scan of a straight wall at x = wall_x with circular legs in front."""
    d = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
    with np.errstate(divide="ignore"):
        r = np.where(d[:, 0] > 1e-6, wall_x / d[:, 0], np.inf)
    for cx, cy, rad in circles:
        b = d @ np.array([cx, cy])
        disc = b * b - (cx * cx + cy * cy - rad * rad)
        hit = disc >= 0
        t = b - np.sqrt(np.where(hit, disc, 0))
        r = np.where(hit & (t > 0) & (t < r), t, r)
    r[~np.isfinite(r) | (r > 20)] = np.nan
    return r.astype(np.float32)


def test_two_legs_in_front_of_a_wall_are_one_pair():
    r = ray_circles([(2.0, 0.15, 0.06), (2.0, -0.15, 0.06)])
    det = SegmentDetector().detect(r, ANGLES)
    assert len(det.legs) == 2
    assert np.allclose(sorted(det.legs[:, 1]), [-0.15, 0.15], atol=0.05)
    assert np.allclose(det.legs[:, 0], 2.0 - 0.03, atol=0.05)  # the arc's centroid is on the near side
    assert (det.scores > 0.8).all()  # paired legs score high
    assert np.hypot(*det.points.T).max() < 3.0  # no wall points kept


def test_a_lone_leg_scores_lower_and_a_wall_is_no_leg():
    r = ray_circles([(1.5, 0.8, 0.06)])
    det = SegmentDetector().detect(r, ANGLES)
    assert len(det.legs) == 1
    assert (det.scores < 0.8).all()
    empty = SegmentDetector().detect(ray_circles([]), ANGLES)
    assert len(empty.legs) == 0 and len(empty) == 0


def test_segments_split_at_jumps():
    r = ray_circles([(2.0, 0.0, 0.1)])
    seg = segment(r, ANGLES)
    assert seg.count >= 3  # wall left, leg, wall right


def test_pairing_is_nearest_first_and_each_leg_once():
    c = np.array([[0.0, 0.0], [0.3, 0.0], [0.5, 0.0], [3.0, 0.0]])
    pairs = pair_legs(c, 0.6)
    assert pairs == [(1, 2)]  # 0.2 apart first; leg 0 is then alone (leg 1 taken)
