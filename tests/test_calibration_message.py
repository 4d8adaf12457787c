"""The calibration message time-sync publishes every second: a malformed one is one clear
MessageError for its consumer (fusion) to report, never an exception that ends it."""

from __future__ import annotations

import math

import pytest

from peopleflow import messages
from peopleflow.io.calibration_file import sensors_of_message


def _wire(**fields) -> dict:
    """A calibration message as fusion reads it: encoded unchecked, decoded unchecked."""
    msg = messages.make("calibration", "timesync", 3, 1, **fields)
    return messages.decode(messages.encode(msg, check=False), check=False)


def test_a_good_calibration_message_gives_each_sensor_pose_and_offset():
    got = sensors_of_message(_wire(reference="sick", sensors={
        "sick": {"x": 0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0},
        "hokuyo": {"x": 5.6, "y": -16.0, "yaw": -3.14, "time_offset_ms": 25364.0, "drift_ppm": 3.5}}))
    assert set(got) == {"sick", "hokuyo"}
    h = got["hokuyo"]
    assert (h.x, h.y, h.yaw, h.time_offset_ms) == (5.6, -16.0, -3.14, 25364.0) and h.extra == {"drift_ppm": 3.5}
    assert isinstance(got["sick"].x, float)


@pytest.mark.parametrize(("fields", "reason"), [
    ({"reference": "sick"}, "sensors"),
    ({"reference": "sick", "sensors": [1, 2]}, "sensors"),
    ({"reference": "sick", "sensors": {"sick": [0, 0, 0]}}, "'sick'"),
    ({"reference": "sick", "sensors": {"sick": {"x": 0.0, "y": 0.0, "yaw": 0.0}}}, "time_offset_ms"),
    ({"reference": "sick", "sensors": {"sick": {"x": "0", "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0}}}, "x"),
    ({"reference": "sick", "sensors": {"sick": {"x": math.nan, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0}}}, "x"),
    ({"reference": "sick", "sensors": {"sick": {"x": 0.0, "y": True, "yaw": 0.0, "time_offset_ms": 0.0}}}, "y"),
    ({"reference": "sick", "sensors": {"sick": {"x": 0.0, "y": 0.0, "yaw": None, "time_offset_ms": 0.0}}}, "yaw"),
    ({"reference": "sick", "sensors": {7: {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0}}}, "7"),
])
def test_a_malformed_calibration_message_is_one_message_error(fields, reason):
    with pytest.raises(messages.MessageError, match=reason) as e:
        sensors_of_message(_wire(**fields))
    assert "\n" not in str(e.value) and str(e.value).startswith("calibration message")


def test_what_is_not_a_calibration_message_is_a_message_error():
    with pytest.raises(messages.MessageError, match="not a calibration message"):
        sensors_of_message(messages.make("tracks", "tracking", 0, 1, tracks=[]))
    with pytest.raises(messages.MessageError):
        sensors_of_message([1, 2, 3])
