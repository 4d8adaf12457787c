"""The codec: every kind has a schema, encodes, decodes and validates; bad input is refused."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from message_examples import examples
from peopleflow import messages

REQUIRED_KINDS = {"scan", "odometry", "foreground", "detections", "tracks", "event", "calibration", "status"}


def test_every_kind_has_a_schema_and_an_example():
    assert REQUIRED_KINDS <= set(messages.kinds())
    assert set(examples()) == set(messages.kinds())


@pytest.mark.parametrize("kind", sorted(examples()))
def test_round_trip(kind):
    msg = examples()[kind]
    back = messages.decode(messages.encode(msg))
    assert back == msg
    for field in ("kind", "v", "source", "seq", "stamp_ns"):
        assert field in back
    doc = json.loads(messages.schema(kind).text)
    assert doc["properties"]["kind"]["const"] == kind


def test_scan_ranges_are_little_endian_float32_with_nan():
    msg = examples()["scan"]
    raw = msgpack.packb(msg, use_bin_type=True)
    ranges = messages.f32_array(messages.decode(raw)["ranges"])
    assert ranges.dtype == np.dtype("<f4") and ranges.size == 1081
    assert np.isnan(ranges[0]) and np.isfinite(ranges[1])


@pytest.mark.parametrize(
    "mutate, why",
    [
        (lambda m: m.pop("stamp_ns"), "stamp_ns"),
        (lambda m: m.update(seq="x"), "seq"),
        (lambda m: m.update(ranges=[1.0, 2.0]), "binary"),
        (lambda m: m.update(kind="nonsense"), "unknown"),
    ],
)
def test_invalid_messages_are_refused(mutate, why):
    msg = dict(examples()["scan"])
    mutate(msg)
    with pytest.raises(messages.MessageError, match=why):
        messages.decode(msgpack.packb(msg, use_bin_type=True))


def test_garbage_is_a_message_error():
    with pytest.raises(messages.MessageError):
        messages.decode(b"\xc1\xff garbage")
    with pytest.raises(messages.MessageError, match="not a map"):
        messages.decode(msgpack.packb([1, 2, 3]))


def test_the_wire_format_is_plain_messagepack():
    """Our codec (msgspec) and the reference msgpack package read each other's bytes: any
    MessagePack reader (Foxglove, a user's script) decodes what is on the bus and in captures."""
    for kind, msg in examples().items():
        ours = messages.encode(msg)
        assert msgpack.unpackb(ours, raw=False) == msg, kind
        assert messages.decode(msgpack.packb(msg, use_bin_type=True)) == msg, kind
    # numpy scalars that slip into a message are written as their Python values
    m = dict(examples()["scan"], seq=np.int64(7), angle_min=np.float32(-2.0))
    back = msgpack.unpackb(messages.encode(m, check=False), raw=False)
    assert back["seq"] == 7 and back["angle_min"] == -2.0
