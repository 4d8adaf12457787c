"""Temporal alignment: coarse-to-fine correlation of activity signals recovers clock offsets."""

from __future__ import annotations

import numpy as np
import pytest

from _calib_synth import Walkers
from peopleflow.algorithms import temporal

EPOCH_NS = 1_375_192_800_000 * 1_000_000


def _foreground(walkers: Walkers, sensor_xy, t_true: np.ndarray, offset_s: float, rng) -> temporal.Foreground:
    """What a sensor at sensor_xy sees of the walkers (the near side of a leg-sized 7 cm
    circle: at laser height one sees legs), stamped on a clock with
    t_ref = t_sensor + offset_s, rounded to whole ms."""
    idx, pts = [], []
    for i, t in enumerate(t_true):
        p = walkers.at(t)
        d = p - np.asarray(sensor_xy)
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        for k in range(-2, 3):  # five points across the visible side
            perp = np.column_stack([-u[:, 1], u[:, 0]]) * (0.025 * k)
            pts.append(p - 0.07 * u + perp + rng.normal(0, 0.01, p.shape))
            idx.append(np.full(len(p), i))
    stamps = np.round((t_true - offset_s) * 1e3).astype(np.int64) * 1_000_000 + EPOCH_NS
    return temporal.Foreground(stamps, np.concatenate(idx), np.concatenate(pts))


@pytest.mark.parametrize("offset_s,seed", [(25.364, 0), (-3.217, 1), (0.0424, 2)])
def test_foreground_offset_coarse_to_fine(offset_s, seed):
    rng = np.random.default_rng(seed)
    w = Walkers(10, 20.0, 12.0, seed=seed)
    ta = np.arange(0.0, 90.0, 0.04) + rng.normal(0, 0.0003, 2250)  # 25 Hz
    tb = np.arange(0.013, 90.0, 0.1) + rng.normal(0, 0.001, 900)  # 10 Hz, its own phase
    fa = _foreground(w, (0.0, 0.0), ta, 0.0, rng)
    fb = _foreground(w, (20.0, 12.0), tb, offset_s, rng)
    res = temporal.foreground_offset(fa, fb)
    assert abs(res.offset_s - offset_s) < 0.010, res.levels
    assert res.score > 0.3 and res.peak_ratio > 1.5 and not res.warnings
    steps = [lv[0] for lv in res.levels if lv[0] > 0]  # step 0: the final parabola fit
    assert steps == sorted(steps, reverse=True) and steps[-1] == 0.001  # coarse to fine, down to 1 ms


def test_search_can_be_limited_around_an_estimate():
    rng = np.random.default_rng(3)
    w = Walkers(8, 20.0, 12.0, seed=3)
    ta = np.arange(0.0, 60.0, 0.04)
    tb = np.arange(0.0, 60.0, 0.1)
    fa = _foreground(w, (0.0, 0.0), ta, 0.0, rng)
    fb = _foreground(w, (20.0, 12.0), tb, 7.5, rng)
    res = temporal.foreground_offset(fa, fb, center_s=7.3, max_offset_s=0.5)
    assert abs(res.offset_s - 7.5) < 0.01
    assert res.levels[0][0] <= 0.1  # a half-second window starts at a fine level


def test_no_shared_movement_is_an_error():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 30.0, 0.1)
    fa = temporal.Foreground(np.round(t * 1e9).astype(np.int64), np.arange(len(t)), rng.uniform(0, 5, (len(t), 2)))
    fb = temporal.Foreground(np.round(t * 1e9).astype(np.int64), np.arange(len(t)), rng.uniform(50, 55, (len(t), 2)))
    with pytest.raises(ValueError, match="no movement in a shared area"):
        temporal.foreground_offset(fa, fb)


def test_signal_offset_of_a_shared_scalar_signal():
    rng = np.random.default_rng(5)
    # a smooth random yaw-rate-like signal seen by two sensors at 7.5 Hz, different phases
    knots = np.cumsum(rng.normal(0, 1, 200))

    def f(t):
        return np.interp(t, np.arange(200) * 0.5, knots)

    ta = np.arange(0.0, 95.0, 1 / 7.5)
    tb = np.arange(0.05, 95.0, 1 / 7.5)
    off = 1.234
    res = temporal.signal_offset(np.round(ta * 1e9).astype(np.int64), f(ta),
                                 np.round((tb - off) * 1e9).astype(np.int64), f(tb))
    assert abs(res.offset_s - off) < 0.01
