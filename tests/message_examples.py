"""One valid example of every message kind, as the services build them."""

from __future__ import annotations

import numpy as np

from peopleflow import messages


def examples() -> dict[str, dict]:
    rng = np.random.default_rng(1)
    ranges = rng.uniform(0.5, 20.0, 1081).astype(np.float32)
    ranges[::7] = np.nan
    t = 1_375_192_800_041_000_000
    m = messages.make
    return {
        "scan": m("scan", "sick", 0, t, sensor="sick", angle_min=-2.356194, angle_increment=0.004363323,
                  range_min=0.05, range_max=20.0, scan_time=0.04, ranges=messages.f32_bytes(ranges)),
        "odometry": m("odometry", "robot", 1, t, sensor="robot", frame="odom", child_frame="base_link",
                      x=1.0, y=2.0, yaw=0.5, vx=0.3, vy=0.0, wz=0.1),
        "foreground": m("foreground", "sick", 2, t, sensor="sick", scan_seq=0, detector="background",
                        points=messages.points_bytes(np.array([[1.0, 2.0], [1.1, 2.0]])),
                        beams=messages.i32_bytes(np.array([10, 11]))),
        "detections": m("detections", "fusion", 3, t, frame=0, scan_seqs={"sick": 0},
                        detections=[{"x": 1.0, "y": 2.0, "score": 0.9, "legs": [[1.0, 1.9], [1.0, 2.1]],
                                     "leg_widths": [0.12, 0.14]}]),
        "tracks": m("tracks", "tracking", 4, t, frame=0, scan_seqs={"sick": 0},
                    tracks=[{"id": 7, "x": 1.0, "y": 2.0, "vx": 0.5, "vy": 0.0, "heading": 0.0, "state": "walk"}],
                    ended=[3]),
        "event": m("event", "events", 5, t, track_id=7, event="enter", x=1.0, y=2.0, angle=3.14159, portal="west"),
        "calibration": m("calibration", "timesync", 6, t, reference="sick",
                         sensors={"sick": {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0},
                                  "hokuyo": {"x": 12.31, "y": 4.02, "yaw": 3.1, "time_offset_ms": 25364.0}}),
        "background": m("background", "fusion", 7, t, sensor="sick", angle_min=-2.356194, angle_increment=0.004363323,
                        mean=messages.f32_bytes(ranges), std=messages.f32_bytes(np.full(1081, 0.02)),
                        count=messages.i32_bytes(np.full(1081, 100))),
        "status": m("status", "fusion", 8, t, service="fusion", state="running", counters={"frames": 10, "lag_ms": 1.5}),
        "flow": m("flow", "fusion", 9, t, service="fusion", acked={"sensor/sick/scan": 41}),
        "end": m("end", "sick", 0, t, stream="sensor/sick/scan", last_seq=41),
        "target": m("target", "follower", 10, t, frame=0, state="follow", track_id=7, range=2.5, bearing=-0.1),
        "cmd": m("cmd", "follower", 11, t, frame=0, v_mps=0.3, w_radps=-0.2, target_id=7),
        "image": m("image", "camera", 10, t, camera="head", format="jpeg", data=b"\xff\xd8\xff\xe0" + bytes(range(256)),
                   frame_id="head_left", right=b"\xff\xd8\xff\xe0" + bytes(range(255, -1, -1))),
    }
