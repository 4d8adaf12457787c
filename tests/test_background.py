"""Background model: farthest stationary object per beam, Welford statistics, gated update."""

from __future__ import annotations

import numpy as np
import pytest

from peopleflow.algorithms import background as bg

A_MIN, A_INC = -np.pi / 2, np.deg2rad(1.0)


def _stack(n: int, beams: int, wall: float, rng: np.random.Generator, noise: float = 0.01) -> np.ndarray:
    return (wall + rng.normal(0.0, noise, (n, beams))).astype(np.float32)


def test_farthest_peak_wins_over_a_person_standing_most_of_the_time():
    rng = np.random.default_rng(1)
    r = _stack(1000, 30, 8.0, rng)
    # beams 10..14: a person stands there for 80% of the recording
    r[:800, 10:15] = (2.5 + rng.normal(0, 0.01, (800, 5))).astype(np.float32)
    m = bg.fit(r, A_MIN, A_INC)
    assert np.all(np.abs(m.mean - 8.0) < 0.005)
    assert np.all(m.count[10:15] == 200) and np.all(m.count[:10] == 1000)


def test_statistics_are_exact_welford_of_the_background_samples():
    rng = np.random.default_rng(2)
    r = _stack(500, 5, 4.0, rng, noise=0.03)
    r[::7, 2] = 1.0  # occasional foreground, must not enter the statistics
    m = bg.fit(iter(list(r)), A_MIN, A_INC)  # an iterator gives the same model as the stack
    m2 = bg.fit(r, A_MIN, A_INC)
    np.testing.assert_array_equal(m.mean, m2.mean)
    for b in range(5):
        samples = r[:, b][r[:, b] > 2.0].astype(np.float64)
        assert m.mean[b] == pytest.approx(samples.mean(), abs=1e-5)
        assert m.std[b] == pytest.approx(max(samples.std(ddof=1), m.std_floor), abs=1e-5)


def test_std_has_a_floor_and_open_space_is_unknown():
    r = np.full((200, 4), 5.0, dtype=np.float32)  # noise-free
    r[:150, 3] = np.nan  # beam 3 sees nothing most of the time (a person passes sometimes)
    m = bg.fit(r, A_MIN, A_INC, std_floor=0.02)
    assert np.all(m.std[:3] == pytest.approx(0.02))
    assert np.isnan(m.mean[3]) and m.count[3] == 0
    fg = bg.foreground_mask(m, np.array([5.0, 4.0, np.nan, 3.0], dtype=np.float32))
    assert fg.tolist() == [False, True, False, True]  # unknown background: any return is foreground


def test_rare_far_outliers_are_not_background():
    rng = np.random.default_rng(3)
    r = _stack(1000, 3, 3.0, rng)
    r[::50, 1] = 12.0  # 2 % of scans: a glint through a window
    m = bg.fit(r, A_MIN, A_INC)
    assert m.mean[1] == pytest.approx(3.0, abs=0.005)


def test_points_are_in_the_sensor_frame():
    r = np.full((10, 3), 2.0, dtype=np.float32)
    m = bg.fit(r, -np.pi / 2, np.pi / 2)
    np.testing.assert_allclose(m.points(), [[0, -2], [2, 0], [0, 2]], atol=1e-5)


def test_update_never_absorbs_a_person_standing_still():
    rng = np.random.default_rng(4)
    m = bg.fit(_stack(300, 10, 6.0, rng), A_MIN, A_INC)
    before = m.mean.copy()
    for _ in range(3000):  # a person stands at beam 4 for a long time
        r = (6.0 + rng.normal(0, 0.01, 10)).astype(np.float32)
        r[4] = 1.5
        bg.update(m, r, bg.foreground_mask(m, r))
    assert m.mean[4] == pytest.approx(before[4], abs=1e-6)
    assert np.all(np.abs(m.mean - 6.0) < 0.01)


def test_update_follows_slow_change_and_a_removed_object_and_can_be_switched_off():
    rng = np.random.default_rng(5)
    r0 = _stack(300, 6, 5.0, rng)
    r0[:, 5] = 2.0  # a parked object in front of the wall on beam 5
    m = bg.fit(r0, A_MIN, A_INC)
    off = bg.fit(r0, A_MIN, A_INC)
    for _ in range(700):
        r = (5.02 + rng.normal(0, 0.01, 6)).astype(np.float32)  # everything a bit farther, object gone
        bg.update(m, r, bg.foreground_mask(m, r), far_reset_scans=600)
        bg.update(off, r, enabled=False)
    assert 5.0 < float(np.mean(m.mean[:5])) < 5.02  # moved towards 5.02, slowly
    assert m.mean[5] == pytest.approx(5.02, abs=0.01)  # the farther surface is the background now
    assert off.mean[5] == pytest.approx(2.0, abs=0.005) and off.scans == 300
