"""The follower's vision stage: camera images -> people measured in metres, placed in the
reference laser's frame -> appearance features of the follower's tracks.

Per image pair (an `image` message with `right`): rectify with the camera's stereo
calibration, find upper bodies and faces in the left image (vision/detect.py; a face
inside a body box is that person's face, a face in no body box a person of its own),
find each box again in the right image, and take its size (width, height in metres) and
its centre (triangulated) from the two. Boxes the cascades found in earlier pairs but miss
in this one are followed by CamShift on their colours for up to CARRY_IMAGES pairs and
measured the same way (the cascades miss a person who turns or is half hidden). The
centre, in the camera frame (x right, y down, z forward), goes into the reference laser's
frame with the camera's `pose` (position, yaw of the optical axis). Each fused frame, the
people of every camera's image nearest in time (within MAX_AGE_NS) are given to the tracks
nearest in bearing (vision/seen.py `give`), as TrackView.features (body_w, body_h, face_w,
face_h: only what was measured) and TrackView.vision_xy.

It runs inside the follower service, not as a service of its own: its only user is the
follower, so it needs no new message kind on the bus (the images are on it already, and
recorded); pairing images with fused frames by stamp in one process is exact, and under
--fast the follower holds a frame until every camera's images have reached its stamp
(`ready`), so a run gives the same commands whatever order the streams arrive in; and on
a 2-core robot one process fewer is worth more than vision running beside the follower.
A mono camera (no `stereo`) or an image without its right half gives no sizes: nothing
to measure in metres, so no features.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..algorithms.follower import TrackView
from ..config import Camera, CameraPose
from ..errors import UserError
from ..vision.camshift import CamShiftTracker
from ..vision.detect import Box, detect_faces, detect_upper_bodies, face_in_body, match_box
from ..vision.seen import Seen, give
from ..vision.stereo import StereoCalibration, box_size, triangulate

MAX_AGE_NS = 200_000_000  # an image farther than this from a frame says nothing about its people
DETECT_HALF_FROM_PX = 640  # images this wide or wider are searched for people at half size
KEEP_IMAGES = 8  # live: measured images kept per camera (a frame uses the one nearest its stamp)


def camera_to_laser(pose: CameraPose, p: np.ndarray) -> tuple[float, float]:
    """A point of the camera frame (x right, y down, z forward) in the laser's plane."""
    forward, left = float(p[2]), -float(p[0])
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    return pose.x + c * forward - s * left, pose.y + s * forward + c * left


CARRY_IMAGES = 5  # a box missed by the cascades is followed by CamShift for at most this many pairs
SAME_BOX_IOU = 0.3  # a CamShift window overlapping a detected box this much is that box


@dataclass
class Carried:
    """A person's boxes (body, face) followed by CamShift since the cascades last found them."""

    body: CamShiftTracker | None
    face: CamShiftTracker | None
    missed: int = 0  # pairs since the cascades found them


def _iou(a: Box, b: Box) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    w = max(0, min(ax + aw, bx + bw) - max(ax, bx))
    h = max(0, min(ay + ah, by + bh) - max(ay, by))
    union = aw * ah + bw * bh - w * h
    return w * h / union if union > 0 else 0.0


def _tracker(img: np.ndarray, box: Box | None) -> CamShiftTracker | None:
    if box is None:
        return None
    try:
        t = CamShiftTracker(img, box)
    except ValueError:
        return None
    return None if t.lost else t


def _carry(carried: list[Carried], left: np.ndarray, found: list[tuple[Box | None, Box | None]]
           ) -> list[tuple[Box | None, Box | None]]:
    """The people the cascades found, plus those of earlier pairs they missed here whom
    CamShift still follows (CamShift keeps the target in the image between detections: the
    cascades miss a person who turns or is half hidden); `carried` becomes the trackers of
    this pair's people."""
    detected = [b for person in found for b in person if b is not None]
    kept: list[Carried] = []
    extra: list[tuple[Box | None, Box | None]] = []
    for c in carried:
        if c.missed + 1 > CARRY_IMAGES:
            continue
        boxes = []
        for t in (c.body, c.face):
            state = t.update(left) if t is not None else None
            boxes.append(state.box if state is not None and state.found else None)
        if all(b is None for b in boxes):
            continue
        if any(b is not None and any(_iou(b, d) >= SAME_BOX_IOU for d in detected) for b in boxes):
            continue  # found again by the cascades: their box is the one
        extra.append((boxes[0], boxes[1]))
        kept.append(Carried(c.body if boxes[0] is not None else None, c.face if boxes[1] is not None else None,
                            c.missed + 1))
    carried[:] = kept + [Carried(_tracker(left, body), _tracker(left, face)) for body, face in found]
    return found + extra


def measure_box(calib: StereoCalibration, left: np.ndarray, right: np.ndarray,
                box: Box) -> tuple[float, float, np.ndarray] | None:
    """(width_m, height_m, centre in the left camera frame) of a box of the left rectified image."""
    m = match_box(left, right, box)
    if m is None or m.disparity_px <= 0:  # zero disparity: at infinity, no size to give
        return None
    size = box_size(calib, box, m.right_box, rectified=True)
    x, y, w, h = box
    cx, cy = x + w / 2, y + h / 2
    centre = triangulate(calib, np.array([[cx, cy]]), np.array([[cx - m.disparity_px, cy]]), rectified=True)[0]
    return size.width_m, size.height_m, centre


def measure_pair(calib: StereoCalibration, pose: CameraPose, left_bgr: np.ndarray,
                 right_bgr: np.ndarray, carried: list[Carried] | None = None) -> list[Seen]:
    """The people of one stereo pair (raw images), in the reference laser's frame. `carried`
    (the camera's CamShift trackers, updated in place): boxes of earlier pairs that the
    cascades miss in this one are followed by their colours and measured all the same."""
    left, right = calib.rectify(left_bgr, right_bgr)
    # the cascades cost ~0.5 s on a 512 px image here: large images are searched at half size
    # (a face at 3 m is still ~25 px of a VGA half), the boxes measured at full size
    k = 2 if left.shape[1] >= DETECT_HALF_FROM_PX else 1
    small = cv2.resize(left, (left.shape[1] // k, left.shape[0] // k), interpolation=cv2.INTER_AREA) if k > 1 else left

    def full(boxes: list[Box]) -> list[Box]:
        return [(x * k, y * k, w * k, h * k) for x, y, w, h in boxes]

    faces = full(detect_faces(small))
    people: list[tuple[Box | None, Box | None]] = []
    for body in full(detect_upper_bodies(small)):
        people.append((body, face_in_body(faces, body)))
    taken = {f for _, f in people if f is not None}
    people += [(None, f) for f in faces if f not in taken]
    if carried is not None:
        people = _carry(carried, left, people)
    out = []
    for body, face in people:
        features: dict[str, float] = {}
        centre = None
        if body is not None and (b := measure_box(calib, left, right, body)) is not None:
            features.update(body_w=b[0], body_h=b[1])
            centre = b[2]
        if face is not None and (f := measure_box(calib, left, right, face)) is not None:
            features.update(face_w=f[0], face_h=f[1])
            centre = f[2] if centre is None else centre
        if centre is None or not np.all(np.isfinite(centre)) or centre[2] <= 0:
            continue
        x, y = camera_to_laser(pose, centre)
        out.append(Seen(x, y, {k: float(v) for k, v in features.items() if math.isfinite(v)}))
    return out


def decode_image(data: bytes) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


class VisionStage:
    """Images of the site's cameras in, features of a frame's tracks out (module docstring).

    `measure(msg)` is the heavy, pure part (safe to run in a worker thread); `add` keeps its
    result; `ready(stamp)` says whether every camera's images have reached a stamp (or the
    camera ended); `attach(stamp, views)` gives the views of a frame their features."""

    def __init__(self, cameras: Sequence[Camera], live: bool, report: Callable[[str], None] = lambda _line: None):
        self.report = report
        # --fast: the images may run far ahead of the frames; each is kept until the frames
        # have passed it (attach), so every frame meets the same images whatever the timing
        self.live = live
        self.cameras = {c.id: c for c in cameras}
        self.calibs: dict[str, StereoCalibration | None] = {}
        for c in cameras:
            if c.stereo is None:
                self.calibs[c.id] = None
                continue
            try:
                self.calibs[c.id] = StereoCalibration.load(c.stereo)
            except (OSError, ValueError) as e:
                raise UserError(f"camera {c.id}: {c.stereo}: not a stereo calibration ({e})") from None
        self.images: dict[str, list[tuple[int, list[Seen]]]] = {c.id: [] for c in cameras}
        self.newest: dict[str, int] = {}
        self.ended: set[str] = set()
        self.counters = {"images": 0, "people_seen": 0, "features_given": 0, "unmeasured_images": 0}
        self._told: set[str] = set()
        self.carried: dict[str, list[Carried]] = {}  # per camera: its people's CamShift trackers

    def measure(self, msg: dict[str, Any]) -> tuple[str, int, list[Seen]]:
        cid, stamp = str(msg["camera"]), int(msg["stamp_ns"])
        calib = self.calibs.get(cid)
        if calib is None or msg.get("right") is None:
            return cid, stamp, []
        left, right = decode_image(msg["data"]), decode_image(msg["right"])
        if left is None or right is None:
            self._once(cid, f"follower: camera {cid}: an image does not decode as {msg.get('format')}; not measured")
            return cid, stamp, []
        size = (left.shape[1], left.shape[0])
        if size != tuple(calib.image_size) or right.shape[:2] != left.shape[:2]:
            self._once(cid, f"follower: camera {cid}: images of {size[0]}x{size[1]} but the stereo calibration is of "
                            f"{calib.image_size[0]}x{calib.image_size[1]}; not measured")
            return cid, stamp, []
        return cid, stamp, measure_pair(calib, self.cameras[cid].pose, left, right, self.carried.setdefault(cid, []))

    def _once(self, cid: str, line: str) -> None:
        if cid not in self._told:
            self._told.add(cid)
            self.report(line)

    def add(self, cid: str, stamp: int, people: list[Seen]) -> None:
        if cid not in self.images:
            return  # a camera this site file does not name
        self.counters["images"] += 1
        self.counters["people_seen"] += len(people)
        kept = self.images[cid]
        kept.append((stamp, people))
        if self.live:
            del kept[:-KEEP_IMAGES]
        self.newest[cid] = max(self.newest.get(cid, stamp), stamp)

    def end(self, cid: str) -> None:
        self.ended.add(cid)

    def ready(self, stamp: int) -> bool:
        return all(cid in self.ended or self.newest.get(cid, -(1 << 62)) >= stamp for cid in self.images)

    def attach(self, stamp: int, views: list[TrackView]) -> list[TrackView]:
        images = []
        for kept in self.images.values():
            # frames come in stamp order: what is too old for this one is too old for the next
            while len(kept) > 1 and kept[0][0] < stamp - MAX_AGE_NS:
                kept.pop(0)
            near = min(kept, key=lambda e: abs(e[0] - stamp), default=None)
            if near is not None and abs(near[0] - stamp) <= MAX_AGE_NS:
                images.append(near[1])
        views, given = give(views, images)
        self.counters["features_given"] += given
        return views
