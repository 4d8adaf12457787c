"""Segments and the 14 (+1) features of Arras et al. 2007 on constructed scans with known
answers, and the compiled pass against the numpy definition (leg_features.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import shared_data_path
from peopleflow.algorithms import leg_features as lf

F = {name: i for i, name in enumerate(lf.ALL_FEATURES)}


def polar(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ranges, angles) of sensor-frame points, in bearing order."""
    a = np.arctan2(points[:, 1], points[:, 0])
    o = np.argsort(a)
    return np.hypot(points[o, 0], points[o, 1]), a[o]


def both(ranges, angles, prev=None, dt=0.0, jump_m=lf.JUMP_M, distance=True):
    """Features from the compiled pass, checked against the numpy definition."""
    seg, X = lf.scan_features(ranges, angles, prev, dt, jump_m, distance)
    ref = lf.split_segments(ranges, angles, jump_m)
    R = lf.segment_features(ref, ranges, prev, dt, distance)
    assert np.array_equal(seg.starts, ref.starts) and np.array_equal(seg.beams, ref.beams)
    assert np.array_equal(seg.labels, ref.labels)
    np.testing.assert_allclose(X, R, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(seg.centroids(), ref.centroids(), rtol=1e-12, atol=1e-12)
    return seg, X


def test_a_straight_line_is_linear_exactly_as_wide_as_it_is_and_not_curved():
    a = np.radians(np.linspace(-10, 10, 41))
    r = 2.0 / np.cos(a)  # the wall x = 2
    seg, X = both(r, a)
    assert seg.count == 1
    x = X[0]
    assert x[F["n_points"]] == 41
    assert x[F["linearity"]] == pytest.approx(0.0, abs=1e-12)
    assert x[F["width"]] == pytest.approx(2 * 2.0 * math.tan(math.radians(10)), rel=1e-12)
    assert x[F["boundary_length"]] == pytest.approx(x[F["width"]], rel=1e-12)  # a line: the path is the chord
    assert x[F["radius"]] == lf.RADIUS_MAX_M  # no circle
    assert x[F["circularity"]] == pytest.approx(0.0, abs=1e-12)  # the circle of infinite radius
    assert x[F["mean_curvature"]] == pytest.approx(0.0, abs=1e-9)
    assert x[F["mean_angular_diff"]] == pytest.approx(0.0, abs=1e-7)
    assert x[F["jump_prev"]] == x[F["jump_next"]] == lf.JUMP_NONE_M  # nothing beside it
    assert x[F["mean_speed"]] == 0.0  # no scan before
    assert x[F["distance"]] == pytest.approx(2.0, rel=1e-12)  # the centroid of a symmetric wall
    # points along y: std (n - 1) and mean distance to the median point are known
    y = 2.0 * np.tan(a)
    assert x[F["std"]] == pytest.approx(np.sqrt(((y - y.mean()) ** 2).sum() / 40), rel=1e-9)
    assert x[F["mad_median"]] == pytest.approx(np.abs(y - np.median(y)).mean(), rel=1e-9)


@pytest.mark.parametrize("radius", [0.05, 0.1, 0.5])
def test_points_on_a_circle_fit_it_exactly(radius):
    centre = np.array([3.0, 0.4])
    th = np.linspace(np.pi - 1.0, np.pi + 1.0, 15) + math.atan2(centre[1], centre[0])  # the side facing the sensor
    pts = centre + radius * np.column_stack([np.cos(th), np.sin(th)])
    r, a = polar(pts)
    seg, X = both(r, a, jump_m=1.0)
    assert seg.count == 1
    x = X[0]
    assert x[F["circularity"]] == pytest.approx(0.0, abs=1e-12)
    assert x[F["radius"]] == pytest.approx(radius, rel=1e-9)
    assert x[F["mean_curvature"]] == pytest.approx(1.0 / radius, rel=1e-9)
    assert x[F["linearity"]] > 0
    step = 2 * radius * math.sin(1.0 / 14)  # the chord between neighbours
    assert x[F["boundary_length"]] == pytest.approx(14 * step, rel=1e-9)
    assert x[F["boundary_regularity"]] == pytest.approx(0.0, abs=1e-9)  # evenly spaced
    assert x[F["mean_angular_diff"]] == pytest.approx(2.0 / 14, rel=1e-7)  # the turn at each point
    assert x[F["width"]] == pytest.approx(2 * radius * math.sin(1.0), rel=1e-9)


def test_no_return_beams_break_segments_and_are_no_points():
    a = np.radians(np.linspace(-10, 10, 41))
    r = 2.0 / np.cos(a)
    for bad in (np.nan, np.inf, 0.0, -1.0):
        rr = r.copy()
        rr[20] = bad
        seg, X = both(rr, a)
        assert seg.count == 2, bad
        assert list(seg.sizes) == [20, 20]
        assert 20 not in seg.beams
        # the jump across the gap is between the valid points either side of it
        gap = math.dist((r[19] * math.cos(a[19]), r[19] * math.sin(a[19])), (r[21] * math.cos(a[21]), r[21] * math.sin(a[21])))
        assert X[0, F["jump_next"]] == pytest.approx(gap) and X[1, F["jump_prev"]] == pytest.approx(gap)
    labels = lf.split_segments(rr, a).beam_labels(len(rr))
    assert labels[20] == -1 and (labels[:20] == 0).all() and (labels[21:] == 1).all()


def test_one_point_segments_are_dropped_but_still_neighbours():
    a = np.radians(np.linspace(-10, 10, 41))
    r = 2.0 / np.cos(a)
    r[20] = 1.0  # one point 1 m in front of the wall
    seg, X = both(r, a)
    assert seg.count == 2 and 20 not in seg.beams
    p19 = (r[19] * math.cos(a[19]), r[19] * math.sin(a[19]))
    p20 = (math.cos(a[20]), math.sin(a[20]))
    assert X[0, F["jump_next"]] == pytest.approx(math.dist(p19, p20))  # to the lone point, not over it
    one = np.full(5, np.nan)
    one[2] = 3.0
    seg, X = both(one, np.radians(np.arange(5.0)))
    assert seg.count == 0 and X.shape == (0, 15)
    seg, X = both(np.full(4, np.nan), np.radians(np.arange(4.0)))
    assert seg.count == 0


def test_the_jump_threshold():
    # two points 0.17 m apart are one segment, 0.19 m apart two
    for gap, count in ((0.17, 1), (0.19, 2)):
        pts = np.array([[2.0, 0.0], [2.0, 0.02], [2.0, 0.04], [2.0, 0.04 + gap], [2.0, 0.06 + gap]])
        r, a = polar(pts)
        seg, _ = both(r, a)
        assert seg.count == count, gap
    pts = np.array([[2.0, 0.0], [2.0, 0.02], [2.0, 0.12], [2.0, 0.14]])
    r, a = polar(pts)
    assert both(r, a, jump_m=0.05)[0].count == 2
    assert both(r, a, jump_m=0.2)[0].count == 1


def test_mean_speed_from_the_scan_before():
    a = np.radians(np.linspace(-10, 10, 41))
    r = 2.0 / np.cos(a)
    prev = r - 0.05
    _, X = both(r, a, prev, dt=0.1)
    assert X[0, F["mean_speed"]] == pytest.approx(0.5)
    prev[:10] = np.nan  # beams without a return before do not count
    prev[10:] = r[10:] + 0.2
    _, X = both(r, a, prev, dt=0.1)
    assert X[0, F["mean_speed"]] == pytest.approx(2.0)
    for p, dt in ((None, 0.1), (prev, 0.0)):  # unknown: 0
        assert both(r, a, p, dt=dt)[1][0, F["mean_speed"]] == 0.0


def test_without_the_distance_feature_the_paper_s_14():
    a = np.radians(np.linspace(-10, 10, 41))
    _, X = both(2.0 / np.cos(a), a, distance=False)
    assert X.shape == (1, 14) and lf.feature_names() == lf.FEATURES and len(lf.FEATURES) == 14


def random_scan(rng, beams=1081):
    a = np.radians(np.linspace(-135, 135, beams))
    r = 4 + np.cumsum(rng.normal(0, 0.05, beams))
    r += (rng.random(beams) < 0.05) * rng.normal(0, 1, beams)
    r[rng.random(beams) < 0.03] = np.nan
    r[rng.random(beams) < 0.01] = 0.0
    return r.astype(np.float32), a


def test_the_compiled_pass_is_the_numpy_definition_on_random_scans():
    rng = np.random.default_rng(5)
    for _ in range(20):
        r, a = random_scan(rng)
        prev, _ = random_scan(rng)
        seg, X = both(r, a, prev, dt=0.1)
        assert seg.count > 20
        assert np.isfinite(X).all()


def test_the_kernel_takes_any_array_it_is_handed():
    rng = np.random.default_rng(1)
    r, a = random_scan(rng)
    ro = np.frombuffer(r.tobytes(), dtype=np.float32)  # read-only, as from the wire
    ref = lf.scan_features(r.astype(np.float64), a)[1]
    for ranges in (ro, r.astype(np.float64)[::1], np.ascontiguousarray(r[::-1])[::-1]):
        np.testing.assert_array_equal(lf.scan_features(ranges, a)[1], ref)
    unit = lf.unit_vectors(a)
    np.testing.assert_array_equal(lf.scan_features(r, a, unit=unit)[1], ref)
    with pytest.raises(ValueError, match="angles"):
        lf.scan_features(r[:-1], a, unit=unit)


@pytest.mark.realdata
def test_the_compiled_pass_is_the_numpy_definition_on_real_scans():
    from peopleflow.io import leg_bags

    data = shared_data_path() / "leg_tracker"
    scans = leg_bags.read_positive(data / "positive_2_extracted.bag")[:40]
    scans += leg_bags.read_negative(data / "negative_2.bag", "/rear_scan")[:40]
    for s in scans:
        both(s.ranges, s.angles, s.prev, s.dt_s)
