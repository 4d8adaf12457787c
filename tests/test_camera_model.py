"""The simulated robot's stereo camera, modelled at the vision stage's output (sim/camera_model.py)."""

from __future__ import annotations

import math

import numpy as np

from peopleflow.sim.camera_model import observe, person_sizes


def truth(rows: list[tuple[int, float, float, float, int]]) -> dict[str, np.ndarray]:
    """(pid, x, y, heading, laser beams on them) in the sensor frame."""
    a = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return {"pid": a[:, 0].astype(np.int64), "x": a[:, 1], "y": a[:, 2], "heading": a[:, 3],
            "beams": a[:, 4].astype(np.int64)}


def test_each_person_keeps_their_sizes_and_people_differ():
    assert person_sizes(7) == person_sizes(7)
    sizes = np.array([person_sizes(pid) for pid in range(1, 200)])
    assert np.all(np.ptp(sizes, axis=0) > 0.03), "people differ in every size"
    assert 0.40 < sizes[:, 0].mean() < 0.50 and 0.55 < sizes[:, 1].mean() < 0.70


def test_only_people_in_view_and_seen_by_the_laser_are_measured_and_faces_only_when_facing():
    rows = [(1, 2.5, 0.0, math.pi, 12),   # ahead, facing the robot
            (2, 3.0, 0.3, 0.0, 10),       # ahead, walking away: no face
            (3, 2.0, 2.0, math.pi, 10),   # 45 deg off the axis: out of view
            (4, 7.0, 0.0, math.pi, 4),    # beyond 6 m
            (5, 4.0, -0.2, math.pi, 0)]   # hidden from the laser by someone nearer
    seen = observe(truth(rows), np.random.default_rng(0))
    assert len(seen) == 2
    near, away = sorted(seen, key=lambda s: s.range)
    assert set(near.features) == {"body_w", "body_h", "face_w", "face_h"}
    assert set(away.features) == {"body_w", "body_h"}
    assert abs(near.range - 2.5) < 0.3 and abs(near.bearing) < 0.05


def test_the_size_error_grows_with_the_range_as_stereos_does():
    rng = np.random.default_rng(1)
    err = {}
    for r in (1.5, 5.0):
        got = [observe(truth([(3, r, 0.0, math.pi, 10)]), rng)[0].features["body_h"] for _ in range(400)]
        err[r] = float(np.std(got))
    true_h = person_sizes(3)[1]
    assert err[1.5] < 0.03 * true_h < err[5.0]
