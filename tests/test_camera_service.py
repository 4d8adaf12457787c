"""A [[camera]] as a source of the graph: `peopleflow run SITE --fast --follow` with a
simulated laser log and a folder of stereo JPEG pairs. Real processes, the real bus, the
real capture read back with mcap's reader."""

from __future__ import annotations

import csv
import math
import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from skimage import data

from busutil import PEOPLEFLOW, free_port, isolated_env, unique_site_name
from peopleflow import graph, messages
from peopleflow.algorithms.follower import TrackView
from peopleflow.config import Camera, CameraPose, load_site
from peopleflow.io.csv_outputs import t_ms
from peopleflow.io.sources import read_sensor
from peopleflow.services.vision import VisionStage
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario
from peopleflow.vision.stereo import StereoCalibration

DISPARITY_PX = 40  # f = 500 px, baseline 0.12 m: the astronaut's face 1.5 m ahead
OFFSET_MS = 500.0  # the camera's clock runs this far behind the reference laser's
IMAGES = 5


def stereo_pair() -> tuple[np.ndarray, np.ndarray]:
    left = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    right = np.empty_like(left)  # everything DISPARITY_PX to the left in the right camera
    right[:, :-DISPARITY_PX] = left[:, DISPARITY_PX:]
    right[:, -DISPARITY_PX:] = left[:, -1:]
    return left, right


def calibration() -> StereoCalibration:
    k = np.array([[500.0, 0.0, 256.0], [0.0, 500.0, 256.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(k, np.zeros(5), k.copy(), np.zeros(5), np.eye(3), np.array([-0.12, 0.0, 0.0]), (512, 512))


def laser_site(tmp: Path, name: str) -> Path:
    """A 6 s simulated hall seen by its reference laser alone (one replayer: a light graph)."""
    path = write_scenario(presets.get("hall"), 6.0, tmp / "sim", seed=3, include_poses=True)
    text = re.sub(r'\n\[\[sensor\]\]\nid = "hokuyo".*?\n\n', "\n", path.read_text(), flags=re.S)
    path.write_text(text.replace('name = "hall"', f'name = "{unique_site_name(name)}"'))
    return path


def laser_stamps(site_path: Path) -> list[int]:
    return sorted({s.stamp_ns for s in read_sensor(load_site(site_path).reference)})


def camera_folder(folder: Path, stamps: list[int]) -> None:
    """JPEG pairs and times.csv on the camera's own clock (OFFSET_MS behind the laser)."""
    folder.mkdir(parents=True)
    left, right = stereo_pair()
    rows = ["name,stamp_ns"]
    for i, stamp in enumerate(stamps):
        cv2.imwrite(str(folder / f"left_{i:03d}.jpg"), left)
        cv2.imwrite(str(folder / f"right_{i:03d}.jpg"), right)
        rows.append(f"left_{i:03d}.jpg,{stamp - int(OFFSET_MS * 1e6)}")
    (folder / "times.csv").write_text("\n".join(rows) + "\n")


def add_camera(site_path: Path, source: str) -> None:
    calibration().save(site_path.parent / "stereo.json")
    site_path.write_text(site_path.read_text() + f'\n[[camera]]\nid = "cam"\nsource = "{source}"\n'
                         f'stereo = "stereo.json"\npose = {{ x = 0.0, y = 0.0, z = 0.5, yaw = 0.0 }}\n'
                         f"time_offset_ms = {OFFSET_MS}\n")


def run(site: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([PEOPLEFLOW, "run", str(site), "--out", str(out), "--fast", "--follow"],
                          env=isolated_env(f"tcp/127.0.0.1:{free_port()}"), capture_output=True, text=True, timeout=120)


def capture(out: Path) -> dict[str, list[tuple[int, bytes]]]:
    """topic -> (publish time, data) of every message of the capture files."""
    topics: dict[str, list[tuple[int, bytes]]] = {}
    for path in sorted(out.glob("*.mcap")):
        with path.open("rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                topics.setdefault(channel.topic, []).append((message.publish_time, message.data))
    return topics


def test_a_camera_folder_is_replayed_recorded_and_measured_by_the_follower(tmp_path):
    site_path = laser_site(tmp_path, "cam")
    stamps = laser_stamps(site_path)
    shown = stamps[10::len(stamps) // IMAGES][:IMAGES]  # spread over the log, on fused frames' stamps
    camera_folder(site_path.parent / "camera", shown)
    add_camera(site_path, "folder:camera")
    out = tmp_path / "out"
    r = run(site_path, out)
    assert r.returncode == 0, r.stderr[-3000:]

    site = load_site(site_path)
    topics = capture(out)
    on_bus = topics[f"pf/{site.name}/camera/cam/image"]
    images = [messages.decode(d) for _t, d in on_bus]  # validated against schemas/image.json
    assert [m["stamp_ns"] for m in images] == shown, "every image once, in order, on the reference clock"
    assert [m["seq"] for m in images] == list(range(IMAGES))
    left_jpeg = (site_path.parent / "camera" / "left_000.jpg").read_bytes()
    assert images[0]["data"] == left_jpeg and images[0]["right"] == (site_path.parent / "camera" / "right_000.jpg").read_bytes()
    for side in ("left", "right"):
        fox = topics[f"foxglove/camera/cam/{side}"]
        assert [t for t, _d in fox] == shown, f"one CompressedImage per image on the {side} channel"
    with (out / next(iter(out.glob("*.mcap"))).name).open("rb") as f:
        schemas = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "foxglove.CompressedImage" in schemas

    frames = sorted({t_ms(s) for s in stamps}, key=float)
    cmd = list(csv.DictReader((out / "cmd.csv").open()))
    assert [row["t_ms"] for row in cmd] == frames, "one command per fused frame, in order"
    # the follower's vision measured the face in every pair (1.5 m ahead of the laser)
    assert f"vision: {IMAGES} images, {IMAGES} people seen" in r.stderr, r.stderr[-2000:]
    assert "camera: cam 5 images" in r.stderr


def test_a_missing_camera_source_is_one_line_and_exit_2(tmp_path):
    site_path = laser_site(tmp_path, "camgone")
    add_camera(site_path, "folder:no-such-folder")
    r = run(site_path, tmp_path / "out")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "[[camera]] 'cam': image folder not found" in lines[0], r.stderr


def test_a_laser_only_site_starts_no_camera_service(tmp_path):
    site = load_site(laser_site(tmp_path, "nocam"))
    assert site.cameras == ()
    for mode in graph.MODES:
        names = [s.name for s in graph.services(site, mode)]
        assert graph.CAMERA not in names
        assert names[-1] == site.reference.id  # the graph as before: the replayer last
    assert graph.consumers(site, graph.scan_stream(site.reference.id), "follow") == ("fusion", graph.RECORDER)


def test_vision_gives_a_measured_person_to_the_track_nearest_in_bearing(tmp_path):
    calibration().save(tmp_path / "stereo.json")
    cam = Camera("cam", "folder:x", "folder", tmp_path, None, tmp_path / "stereo.json", CameraPose(z=0.5), )
    vision = VisionStage([cam], live=False)
    left, right = stereo_pair()
    ok = lambda img: cv2.imencode(".jpg", img)[1].tobytes()  # noqa: E731
    msg = {"camera": "cam", "stamp_ns": 1_000_000_000, "data": ok(left), "right": ok(right), "format": "jpeg"}
    assert not vision.ready(1_000_000_000)
    vision.add(*vision.measure(msg))
    assert vision.ready(1_000_000_000) and not vision.ready(1_000_000_001)
    # the face is 1.5 m ahead, a little to the left (the astronaut is left of the image centre)
    near, off, far = TrackView(1, 1.5, 0.05), TrackView(2, 1.5, -0.6), TrackView(3, 3.0, 0.1)
    views = vision.attach(1_050_000_000, [off, near, far])
    assert views[0].features == {} and views[2].features == {}
    assert views[1].features.keys() == {"face_w", "face_h"}
    assert 0.15 < views[1].features["face_w"] < 0.4 and math.isclose(views[1].features["face_w"], views[1].features["face_h"], rel_tol=0.1)
    # ... and where the camera saw it, for the follower to fuse with the laser's position
    assert views[0].vision_xy is None and views[1].vision_xy is not None
    assert math.hypot(views[1].vision_xy[0] - 1.5, views[1].vision_xy[1] - 0.05) < 0.3
    assert vision.attach(2_000_000_000, [near])[0].features == {}, "an image 1 s old says nothing"


@pytest.mark.parametrize("source, error", [("webcam:0", "expected folder:PATH"), ("video:none.mp4", "video file not found")])
def test_camera_site_errors_are_one_line(tmp_path, source, error):
    site_path = laser_site(tmp_path, "camerr")
    add_camera(site_path, source)
    with pytest.raises(Exception) as e:
        load_site(site_path)
    assert error in str(e.value) and "\n" not in str(e.value)


@pytest.mark.realtime  # paced on the wall clock: with the other real-time tests, one at a time
def test_a_live_paced_camera_run_ends_by_itself(tmp_path):
    """Paced at recorded speed (x4), a camera site's run ends by itself with every output: every
    stage listens before the first scan or image is due (supervisor: sources start last), so
    none misses its input's first frames or its end marker."""
    site_path = laser_site(tmp_path, "camlive")
    stamps = laser_stamps(site_path)
    shown = stamps[10::len(stamps) // IMAGES][:IMAGES]
    camera_folder(site_path.parent / "camera", shown)
    add_camera(site_path, "folder:camera")
    out = tmp_path / "out"
    r = subprocess.run([PEOPLEFLOW, "run", str(site_path), "--out", str(out), "--follow", "--speed", "4"],
                       env=isolated_env(f"tcp/127.0.0.1:{free_port()}"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    site = load_site(site_path)
    images = [messages.decode(d) for _t, d in capture(out)[f"pf/{site.name}/camera/cam/image"]]
    assert [m["stamp_ns"] for m in images] == shown, "every image once, in order"
    frames = {t_ms(s) for s in stamps}
    cmd = list(csv.DictReader((out / "cmd.csv").open()))
    assert {row["t_ms"] for row in cmd} == frames, "a command per fused frame: the follower saw every tracks message"
    assert list(csv.DictReader((out / "tracks.csv").open())), "tracking saw the frames"
    assert f"vision: {IMAGES} images" in r.stderr, r.stderr[-2000:]


def test_camshift_keeps_a_person_the_cascades_miss_for_a_few_pairs(tmp_path, monkeypatch):
    """The cascades find the astronaut's face in the first pair and miss it in the next ones
    (monkeypatched: as when a person turns or is half hidden): CamShift follows the box by its
    colours, so the face is still measured, moved with the image, for CARRY_IMAGES pairs."""
    from peopleflow.services import vision as vision_mod

    calibration().save(tmp_path / "stereo.json")
    cam = Camera("cam", "folder:x", "folder", tmp_path, None, tmp_path / "stereo.json", CameraPose(z=0.5), )
    stage = VisionStage([cam], live=False)
    ok = lambda img: cv2.imencode(".png", img)[1].tobytes()  # noqa: E731

    def pair_msg(k: int, shift_px: int) -> dict:
        left, right = (np.roll(img, shift_px, axis=1) for img in stereo_pair())
        return {"camera": "cam", "stamp_ns": k, "data": ok(left), "right": ok(right), "format": "png"}

    (first,) = stage.measure(pair_msg(1, 0))[2]
    monkeypatch.setattr(vision_mod, "detect_faces", lambda *_a, **_k: [])
    monkeypatch.setattr(vision_mod, "detect_upper_bodies", lambda *_a, **_k: [])
    carried = [stage.measure(pair_msg(2 + k, -6 * (k + 1)))[2] for k in range(vision_mod.CARRY_IMAGES + 1)]
    assert all(len(seen) == 1 for seen in carried[:-1]) and carried[-1] == []
    kept = carried[0][0]
    assert set(kept.features) == {"face_w", "face_h"}
    assert math.isclose(kept.features["face_w"], first.features["face_w"], rel_tol=0.25)
    # the image content moved left, so the face did: further to the robot's left (larger bearing)
    assert first.bearing < kept.bearing < carried[2][0].bearing
