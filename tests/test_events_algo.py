"""Events from tracks: enter/exit once per track that starts/ends in a portal, at its
first/last detection; walk/stop on every state change including the first."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from peopleflow.algorithms.events import EventDetector, point_in_polygon

PORTAL = ("west", ((-1.0, -1.0), (0.5, -1.0), (0.5, 1.0), (-1.0, 1.0)))


def tr(tid, x, y, state, first=(0, 0.0, 0.0), last=None, heading=0.0):
    last = last or (0, x, y)
    return SimpleNamespace(id=tid, x=x, y=y, heading=heading, state=state, first_ns=first[0], first_x=first[1],
                           first_y=first[2], last_ns=last[0], last_x=last[1], last_y=last[2])


def test_point_in_polygon():
    poly = PORTAL[1]
    assert point_in_polygon([0.0, 2.0, 0.49], [0.0, 0.0, 0.99], poly).tolist() == [True, False, True]


def test_enter_walk_stop_exit():
    det = EventDetector([PORTAL])
    ev = det.frame(100, [tr(1, 0.2, 0.0, "walk", first=(60, 0.0, 0.0))])
    assert [(e.event, e.t_ns, e.portal) for e in ev] == [("enter", 60, "west"), ("walk", 100, "")]
    assert det.frame(140, [tr(1, 1.0, 0.0, "walk")]) == []  # no change, no event
    ev = det.frame(180, [tr(1, 2.0, 0.0, "stop", heading=1.0)])
    assert [(e.event, e.angle) for e in ev] == [("stop", 1.0)]
    ev = det.frame(220, [], ended=[tr(1, 0.0, 0.3, "walk", last=(200, 0.0, 0.3))])
    assert [(e.event, e.t_ns, e.portal) for e in ev] == [("exit", 200, "west")]
    assert det.frame(260, [], ended=[1]) == []  # exit once


def test_no_enter_outside_a_portal_and_exit_by_id():
    det = EventDetector([PORTAL])
    ev = det.frame(100, [tr(2, 5.0, 5.0, "stop", first=(80, 5.0, 5.0), last=(100, 0.0, 0.0))])
    assert [e.event for e in ev] == ["stop"]
    # ended by id: the last reported row (its last detection in the portal) stands for it
    ev = det.frame(140, [], ended=[2])
    assert [(e.event, e.t_ns) for e in ev] == [("exit", 100)]


def test_flush_ends_the_living_tracks():
    det = EventDetector([PORTAL])
    det.frame(100, [tr(3, 0.0, 0.0, "walk", first=(90, 3.0, 3.0), last=(100, 0.0, 0.0))])
    ev = det.flush()
    assert [(e.event, e.portal) for e in ev] == [("exit", "west")]
    assert np.isfinite(ev[0].angle)


def test_portal_test_of_one_point_agrees_with_the_vectorised_one():
    from peopleflow.algorithms.events import _inside, point_in_polygon

    rng = np.random.default_rng(4)
    concave = [(0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (2.0, 1.0), (0.0, 3.0)]  # a notch from above
    pts = rng.uniform(-1, 5, (500, 2))
    vec = point_in_polygon(pts[:, 0], pts[:, 1], concave)
    assert [_inside(x, y, concave) for x, y in pts] == vec.tolist()
    assert vec.any() and not vec.all()
    assert not _inside(2.0, 2.0, concave) and _inside(1.0, 0.5, concave)  # in the notch; inside
