"""Stages that read only some fields of a message decode it straight into those fields:
they must read what a full decode reads, fill the documented defaults, and refuse (as a
bad message, never a crash) what does not fit."""

from __future__ import annotations

import pytest

from message_examples import examples
from peopleflow import messages
from peopleflow.algorithms.tracker import detections_array
from peopleflow.stages import decode_detections, decode_tracks

T0 = 1_375_192_800_000_000_000


def test_events_read_the_tracks_and_their_first_and_last_detection():
    track = {"id": 7, "x": 1.0, "y": 2.0, "vx": 0.0, "vy": 0.0, "heading": 0.5, "state": "walk",
             "first_ns": T0 - 10**9, "first_x": -3.0, "first_y": 2.5, "last_ns": T0, "last_x": 1.0, "last_y": 2.0}
    bare = {k: track[k] for k in ("id", "x", "y", "vx", "vy", "heading", "state")}  # the schema's required fields
    msg = decode_tracks(messages.encode(messages.make("tracks", "tracking", 4, T0, frame=4, tracks=[track, bare],
                                                      ended=[3])))
    assert (msg.seq, msg.stamp_ns, msg.frame, msg.ended) == (4, T0, 4, [3])
    full, filled = msg.tracks
    assert (full.first_ns, full.first_x, full.last_x) == (T0 - 10**9, -3.0, 1.0)
    # without them, the first and last detection are this frame's own position and time
    assert (filled.first_ns, filled.first_x, filled.first_y, filled.last_ns, filled.last_x) == (T0, 1.0, 2.0, T0, 1.0)


def test_the_tracker_reads_detections_as_people():
    d = examples()["detections"]
    msg = decode_detections(messages.encode(d))
    assert msg.seq == d["seq"] and msg.stamp_ns == d["stamp_ns"]
    assert [(p.x, p.y, p.score) for p in msg.detections] == [(q["x"], q["y"], q["score"]) for q in d["detections"]]
    assert all(p.prior == -1 for p in msg.detections)
    assert [list(map(list, p.legs)) for p in msg.detections] == [q.get("legs", []) for q in d["detections"]]
    # and as the tracker's detection rows: position, score, up to two legs, no prior
    rows = detections_array(msg.detections)
    for row, q in zip(rows.tolist(), d["detections"], strict=True):
        legs = q.get("legs", [])[:2]
        assert row[:4] == [q["x"], q["y"], q["score"], len(legs)]
        assert row[4:4 + 2 * len(legs)] == [v for leg in legs for v in leg] and row[8] == -1


@pytest.mark.parametrize("decode, kind, field, value", [
    (decode_tracks, "tracks", "tracks", [{"id": 1, "x": "left", "y": 0.0, "heading": 0.0, "state": "walk"}]),
    (decode_tracks, "tracks", "tracks", [{"id": 1, "x": 0.0, "y": 0.0, "heading": 0.0}]),  # no state
    (decode_detections, "detections", "detections", [{"x": 0.0, "y": 0.0, "score": "high"}]),
    (decode_detections, "detections", "detections", None),
])
def test_what_does_not_fit_is_a_bad_message(decode, kind, field, value):
    msg = messages.make(kind, "test", 0, T0, frame=0)
    msg[field] = value
    with pytest.raises(messages.MessageError):
        decode(messages.encode(msg, check=False))
    with pytest.raises(messages.MessageError):
        decode(b"\xc1 not msgpack")
