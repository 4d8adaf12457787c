"""ICP: global search without a guess, trimmed point-to-line refinement, DE-tuned trimming,
free-space check and the ambiguity warning, on synthetic rooms seen from two poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _calib_synth import Scene, raycast, room, sensor_angles
from peopleflow.algorithms import background as bg
from peopleflow.algorithms import icp

SICK = sensor_angles(1081, -135.0, 0.25)
HOK = sensor_angles(721, -90.0, 0.25)


def _model(scene: Scene, pose, angles, n: int = 40, seed: int = 0) -> bg.BackgroundModel:
    rng = np.random.default_rng(seed)
    r = np.stack([raycast(scene, pose, angles, noise=0.01, rng=rng) for _ in range(n)])
    return bg.fit(r, float(angles[0]), float(angles[1] - angles[0]))


def _view(m: bg.BackgroundModel) -> icp.View:
    return icp.View(m.angle_min, m.angle_increment, m.mean)


def test_pose_algebra():
    a, b = (1.0, -2.0, 0.7), (0.3, 0.4, -2.9)
    p = np.array([[1.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_allclose(icp.transform(icp.transform(p, b), a), icp.transform(p, icp.compose(a, b)))
    np.testing.assert_allclose(icp.transform(icp.transform(p, a), icp.invert(a)), p, atol=1e-12)


@pytest.mark.parametrize("pose_a,pose_b", [
    ((2.0, 3.0, 0.3), (16.5, 8.2, 2.6)),
    ((10.0, 1.0, 1.57), (10.0, 11.0, -1.5)),
    ((1.0, 1.0, 0.8), (19.0, 1.0, 2.4)),
])
def test_align_without_initial_guess(pose_a, pose_b):
    sc = room()
    ma, mb = _model(sc, pose_a, SICK), _model(sc, pose_b, HOK, seed=1)
    truth = icp.compose(icp.invert(pose_a), pose_b)
    res = icp.align(ma.points(), mb.points(), ref_view=_view(ma), mov_view=_view(mb))
    dt, dyaw = icp.pose_distance(res.pose, truth)
    assert dt < 0.01 and math.degrees(dyaw) < 0.1, (res.pose, truth)
    assert res.rmse < 0.01 and res.overlap > 0.3 and res.conflict < 0.02
    assert 0.15 <= res.keep <= 1.0
    assert not any(w.startswith("ambiguous") for w in res.warnings)


def test_initial_guess_is_used():
    sc = room()
    pa, pb = (2.0, 3.0, 0.3), (16.5, 8.2, 2.6)
    ma, mb = _model(sc, pa, SICK), _model(sc, pb, HOK, seed=1)
    truth = icp.compose(icp.invert(pa), pb)
    guess = (truth[0] + 0.3, truth[1] - 0.2, truth[2] + math.radians(3))
    res = icp.align(ma.points(), mb.points(), init=guess, tune=False)
    dt, dyaw = icp.pose_distance(res.pose, truth)
    assert dt < 0.01 and math.degrees(dyaw) < 0.1


def test_a_rough_guess_is_enough():
    sc = room()
    pa, pb = (2.0, 3.0, 0.3), (16.5, 8.2, 2.6)
    ma, mb = _model(sc, pa, SICK), _model(sc, pb, HOK, seed=1)
    truth = icp.compose(icp.invert(pa), pb)
    guess = (truth[0] - 1.5, truth[1] + 1.0, truth[2] - math.radians(25))  # a hand-measured pose
    res = icp.align(ma.points(), mb.points(), init=guess, ref_view=_view(ma), mov_view=_view(mb), tune=False)
    dt, dyaw = icp.pose_distance(res.pose, truth)
    assert dt < 0.01 and math.degrees(dyaw) < 0.1


def test_symmetric_room_is_reported_ambiguous():
    sc = Scene(segments=[(0, 0, 12, 0), (12, 0, 12, 6), (12, 6, 0, 6), (0, 6, 0, 0)])  # plain rectangle
    pa, pb = (6.0, 3.0, 0.0), (6.0, 3.0, math.pi / 2)  # both in the middle: mirror poses fit alike
    ma, mb = _model(sc, pa, SICK), _model(sc, pb, SICK, seed=1)
    res = icp.align(ma.points(), mb.points(), ref_view=_view(ma), mov_view=_view(mb), tune=False)
    assert any(w.startswith("ambiguous") for w in res.warnings), res.warnings


def test_small_overlap_is_reported():
    rng = np.random.default_rng(0)
    a = np.column_stack([np.linspace(0, 10, 400), np.zeros(400)])  # one wall ...
    b = np.vstack([a[:40] + rng.normal(0, 0.002, (40, 2)),  # ... of which the other sees 10 %
                   np.column_stack([rng.uniform(20, 30, 360), rng.uniform(5, 9, 360)])])
    res = icp.align(a, b, init=(0.0, 0.0, 0.0), tune=False)
    assert any(w.startswith("small overlap") for w in res.warnings)


def test_trimming_is_tuned_down_for_outliers():
    sc = room()
    pa = (5.0, 6.0, 0.0)
    ma = _model(sc, pa, SICK)
    pts = ma.points()
    rng = np.random.default_rng(2)
    mov = np.vstack([pts[::2], rng.uniform(-10, 10, (len(pts) // 2, 2))])  # half outliers
    ref = icp.Reference.of(pts)
    keep, run = icp.tune_keep(ref, mov, (0.05, -0.05, 0.01))
    assert keep < 0.6
    dt, dyaw = icp.pose_distance(run.pose, (0.0, 0.0, 0.0))
    assert dt < 0.005 and dyaw < math.radians(0.05)
