"""Foreground against a per-beam background: threshold in beam spreads with a floor,
blobs of 1-2 points dropped, returns farther than the background never foreground."""

from __future__ import annotations

import numpy as np

from peopleflow.algorithms.detectors import (
    BackgroundDetector,
    BoostedDetector,
    Detection,
    Detector,
    SegmentDetector,
    make_detector,
)
from peopleflow.algorithms.foreground import ForegroundParams, foreground, threshold_mask

N = 361
ANGLES = np.radians(np.linspace(-90, 90, N))


def wall(r: float = 5.0) -> np.ndarray:
    return np.full(N, r, dtype=np.float32)


def test_person_is_foreground_and_small_blobs_are_dropped():
    mean, std = wall(), np.full(N, 0.02, dtype=np.float32)
    r = wall().copy()
    r[100:110] = 3.0  # a leg-sized blob of 10 beams
    r[200] = 2.0  # one-beam spike
    r[250:252] = 2.5  # two-beam blob
    pts, beams, labels = foreground(r, ANGLES, mean, std)
    assert set(beams.tolist()) == set(range(100, 110))
    assert len(np.unique(labels)) == 1
    assert np.allclose(np.hypot(*pts.T), 3.0)


def test_farther_than_background_is_not_foreground():
    mean, std = wall(), np.full(N, 0.02, dtype=np.float32)
    r = wall().copy()
    r[50:60] = 7.0  # through a gap that is normally closed: an error, not a person
    assert not threshold_mask(r, mean, std, ForegroundParams()).any()


def test_threshold_is_in_units_of_the_beam_spread_with_a_floor():
    mean = wall()
    std = np.full(N, 0.02, dtype=np.float32)
    std[:180] = 0.2  # noisy half (e.g. grazing incidence)
    r = wall() - 0.3  # 0.3 m nearer everywhere
    m = threshold_mask(r, mean, std, ForegroundParams(k_sigma=3.0, floor_m=0.1))
    assert not m[:180].any()  # 0.3 < 3 * 0.2
    assert m[180:].all()  # 0.3 > max(3 * 0.02, 0.1)
    m = threshold_mask(wall() - 0.08, mean, std, ForegroundParams(k_sigma=3.0, floor_m=0.1))
    assert not m.any()  # below the floor even where 3 sigma is only 0.06


def test_unknown_background_sees_anything_as_foreground():
    mean = np.full(N, np.nan, dtype=np.float32)
    std = np.full(N, 0.02, dtype=np.float32)
    r = np.full(N, np.nan, dtype=np.float32)
    r[10:15] = 4.0
    _, beams, _ = foreground(r, ANGLES, mean, std)
    assert beams.tolist() == list(range(10, 15))


def test_background_detector_learns_then_detects():
    det = BackgroundDetector(None, bg=__import__("peopleflow.algorithms.detectors", fromlist=["x"]).BackgroundParams(learn_scans=20))
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = det.detect(wall() + rng.normal(0, 0.01, N).astype(np.float32), ANGLES)
        assert not d.ready and len(d) == 0
    r = wall().copy()
    r[100:108] = 2.0
    d = det.detect(r, ANGLES)
    assert d.ready and set(d.beams.tolist()) == set(range(100, 108))
    assert isinstance(det, Detector) and isinstance(d, Detection)


def test_make_detector_picks_by_name():
    assert isinstance(make_detector("background"), BackgroundDetector)
    assert isinstance(make_detector("segments"), SegmentDetector)
    assert isinstance(make_detector("boosted"), BoostedDetector)  # the shipped model
    try:
        make_detector("boostd")
    except ValueError as e:
        assert "boostd" in str(e) and "boosted" in str(e)
    else:
        raise AssertionError("unknown detector accepted")


def test_unknown_beams_of_a_saved_model_learn_a_steady_return():
    from peopleflow.algorithms.background import BackgroundModel
    from peopleflow.algorithms.detectors import BackgroundParams

    mean = wall()
    mean[40:50] = np.nan  # saved model: "no return" beams (a grazing wall with many dropouts)
    model = BackgroundModel(mean, np.full(N, 0.02, dtype=np.float32), np.zeros(N, dtype=np.int32), ANGLES[0],
                            float(ANGLES[1] - ANGLES[0]))
    det = BackgroundDetector(model, bg=BackgroundParams(fill_scans=40, fill_fraction=0.4))
    grazing = wall().copy()
    grazing[40:50] = 1.8
    dropout = grazing.copy()
    dropout[40:50] = np.nan
    first = det.detect(grazing, ANGLES)
    assert set(first.beams.tolist()) == set(range(40, 50))  # foreground until learnt
    for k in range(40):
        det.detect(grazing if k % 2 else dropout, ANGLES)
    assert len(det.detect(grazing, ANGLES)) == 0  # now background
    person = grazing.copy()
    person[100:108] = 2.0
    assert set(det.detect(person, ANGLES).beams.tolist()) == set(range(100, 108))


def test_a_stack_of_scans_gives_what_each_scan_gives_alone():
    """--fast runs a batch of one sensor's scans through the detector as one stack."""
    from peopleflow.algorithms.foreground import foreground_many

    rng = np.random.default_rng(0)
    mean, std = wall(), np.full(N, 0.02, dtype=np.float32)
    scans = []
    for k in range(6):
        r = wall().copy() + rng.normal(0, 0.01, N).astype(np.float32)
        r[k * 40:k * 40 + 8] = 2.0 + 0.1 * k  # a leg
        r[N - 5:] = 1.0 + 0.01 * k  # a blob at the very end: must not run into the next scan's start
        r[:2] = 1.0  # a two-beam blob at the start: dropped, even right after the previous scan's blob
        if k == 3:
            r[:] = np.nan  # a scan that saw nothing
        scans.append(r)
    stack = np.stack(scans)
    many = foreground_many(stack, ANGLES, mean, std)
    assert len(many) == len(scans)
    for r, (pts, beams, labels) in zip(scans, many, strict=True):
        p1, b1, l1 = foreground(r, ANGLES, mean, std)
        assert np.array_equal(pts, p1) and np.array_equal(beams, b1) and np.array_equal(labels, l1)
    assert len(many[3][0]) == 0 and len(np.unique(many[0][2])) == 2
    det = BackgroundDetector(type("M", (), {"mean": mean, "std": std})(), bg=None)
    assert [len(d) for d in det.detect_many(stack, ANGLES)] == [len(m[0]) for m in many]
