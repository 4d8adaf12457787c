"""The chain's stages at the level of messages: fusion, tracking, events, follower.

Each stage takes the messages of its inputs (as decoded from the bus) and returns the
messages it publishes (dicts for messages.encode); it holds no bus, no file, no clock
(a live stage is given the time). The services (`services/fusion.py`, `tracking.py`,
`events.py`) are thin adapters around them: decode, call the stage, encode, publish,
acknowledge. `Chain` strings the same stages together in one process for scripts,
tools and tests: every message goes through the same encoding and decoding as on the
bus and the same CSV writer as the recorder's, so a `Chain` on an input writes the bytes
`peopleflow run --fast` writes on it.

The person detectors of each sensor (`detector = ...` in the site file) plug in below
the fusion stage (algorithms/detectors.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from . import graph, messages
from .algorithms.events import Event, EventDetector

if TYPE_CHECKING:
    from .algorithms.detectors import Detection
    from .algorithms.fusion import FreeSpace, FusedFrame, SensorPoints
    from .algorithms.pipeline import Params, SensorCal, SensorStage
    from .algorithms.tracker import TrackOut

# The fusion and tracking stages import their algorithms (numba, scipy) when they are made:
# the events service needs none of them and starts without their import time.

CLUSTER_BATCH = 64  # frames clustered in one mean shift call (--fast; beyond this, no gain: bench)
TRACKS_FRESH_NS = 300_000_000  # tracks older than this are not used for motion compensation
ODOM_WAIT_S = 0.2  # live: a mobile sensor's scan waits at most this long for the odometry after it

Report = Callable[[str], None]


# ---------------------------------------------------------------- fusion


def sensor_stages(site: Any, params: Params, calibration: dict[str, SensorCal],
                  backgrounds: dict[str, Any]) -> dict[str, SensorStage]:
    """One detection stage per sensor: its detector, its clock offset and its pose."""
    from .algorithms.detectors import make_detector
    from .algorithms.pipeline import SensorCal, SensorStage

    stages = {}
    for s in site.sensors:
        cal = calibration.get(s.id)
        if cal is None:  # preflight made sure only the reference can lack a pose
            cal = SensorCal(s.pose.x, s.pose.y, s.pose.yaw, 0.0) if s.pose else SensorCal()
        model = s.leg_model if s.detector == "boosted" else backgrounds.get(s.id)
        det = make_detector(s.detector, params.fusion_table, model, s.range_max)
        stages[s.id] = SensorStage(s.id, det, cal, s.mobile)
    return stages


def detections_message(seq: int, fr: FusedFrame, people: list, ref_pose: tuple[float, float, float] | None) -> dict:
    from .algorithms.fusion import inverse_pose

    dets = []
    for p in people:
        # legs: (x, y) tuples of floats, written as msgpack arrays like lists
        d: dict[str, Any] = {"x": p.x, "y": p.y, "score": p.score, "legs": p.legs, "sensors": sorted(p.sensors)}
        if p.leg_widths and all(math.isfinite(w) for w in p.leg_widths):
            d["leg_widths"] = [round(float(w), 3) for w in p.leg_widths]  # millimetres: as fine as a laser sees
        if ref_pose is not None:
            sx, sy = inverse_pose(np.array([[p.x, p.y]]), *ref_pose)[0]
            d["sx"], d["sy"] = float(sx), float(sy)
        dets.append(d)
    fields: dict[str, Any] = dict(frame=fr.frame, scan_seqs=dict(fr.scan_seqs), detections=dets,
                                  points=messages.points_bytes(fr.points))
    if fr.free:
        fields["free"] = [dict(sensor=f.sensor, x=f.x, y=f.y, yaw=f.yaw, angle_min=f.angle_min,
                               angle_increment=f.angle_increment, bins=len(f.ranges)) for f in fr.free]
        fields["free_ranges"] = messages.f32_bytes(np.concatenate([f.ranges for f in fr.free]))
    if ref_pose is not None:
        fields["ref_pose"] = [float(v) for v in ref_pose]
    return messages.make("detections", "fusion", seq, fr.t_ns, **fields)


def calibration_sensors(msg: dict) -> dict[str, SensorCal]:
    """The sensors of a calibration message, checked: MessageError names what is wrong (a
    malformed message is bad input, never a crash of the stage that reads it)."""
    from .algorithms.pipeline import SensorCal
    from .io.calibration_file import sensors_of_message

    return {sid: SensorCal(c.x, c.y, c.yaw, c.time_offset_ms) for sid, c in sensors_of_message(msg).items()}


@dataclass
class Frame:
    """A detections message and, per sensor, the scans it is done with (to acknowledge)."""

    message: dict[str, Any]
    acks: dict[str, int]


class FusionStage:
    """Every sensor's scans (and odometry, calibration, live tracks) -> foreground per scan
    and fused people detections per reference scan.

    `live=False` is the strict order of `--fast` and of `Chain`: a frame at t waits for
    every sensor's data past t, and a mobile sensor's scan waits for the odometry after
    it, so the same input gives the same frames whatever order the streams interleave in.
    Live, frames go out at once (a slower sensor's latest scan moved by the tracked
    people's motion) and a scan waits at most ODOM_WAIT_S for its odometry.
    """

    def __init__(self, reference: str, params: Params, stages: dict[str, SensorStage], live: bool,
                 report: Report = lambda _line: None):
        from .algorithms.fusion import Fuser
        from .algorithms.pipeline import people_of_frames

        self.p = params
        self.stages = stages
        self.reference = reference
        self.fuser = Fuser(self.reference, list(stages), params.fusion)
        self._people_of_frames = people_of_frames
        self.live = live
        self.report = report
        self.seq = 0
        self.fg_seq = {s: 0 for s in stages}
        self.last_scan_seq: dict[str, int] = {}
        self.end_pending: dict[str, int] = {}  # sensors whose end marker overtook their last scans
        self.motion: tuple[int, np.ndarray, np.ndarray] | None = None  # stamp, positions, velocities
        self.held: dict[str, list[tuple[dict, float | None]]] = {s: [] for s, st in stages.items() if st.mobile}
        self.odom_t: dict[str, int] = {}  # per mobile sensor: its latest odometry (reference clock)
        self.odom_ended: set[str] = set()
        self.bad = 0
        self.scans = 0

    # -- inputs ------------------------------------------------------------------

    def on_scans(self, sensor: str, msgs: list[dict], wall: float | None = None) -> list[dict]:
        """A sensor's scan messages, in order -> their foreground messages."""
        if sensor in self.held:
            self.held[sensor].extend((m, wall) for m in msgs)
            return self._release(sensor, wall)
        return self._process(sensor, msgs, wall)

    def on_odom(self, sensor: str, msg: dict, wall: float | None = None) -> list[dict]:
        """Odometry of a mobile sensor -> the foreground of the scans it let through."""
        st = self.stages[sensor]
        if st.odom is None:
            return []
        t = st.t_ref(int(msg["stamp_ns"]))
        st.odom.add(t, float(msg["x"]), float(msg["y"]), float(msg["yaw"]))
        self.odom_t[sensor] = max(self.odom_t.get(sensor, t), t)
        return self._release(sensor, wall)

    def on_calibration(self, msg: dict) -> None:
        for sid, c in calibration_sensors(msg).items():
            if sid in self.stages:
                self.stages[sid].cal = c

    def on_tracks(self, msg: dict) -> None:
        """Live: the tracked people, for motion compensation of the other sensors' scans."""
        trs = msg.get("tracks", [])
        self.motion = (int(msg["stamp_ns"]), np.array([[t["x"], t["y"]] for t in trs]).reshape(-1, 2),
                       np.array([[t["vx"], t["vy"]] for t in trs]).reshape(-1, 2))

    def on_end(self, msg: dict, wall: float | None = None) -> list[dict]:
        """An end-of-stream marker -> the foreground of scans that no longer wait."""
        src, stream = msg.get("source"), msg.get("stream", "")
        if src not in self.stages:
            return []
        if stream == graph.odom_stream(src) and src in self.held:
            self.odom_ended.add(src)
            return self._release(src, wall)
        if stream == graph.scan_stream(src):
            if int(msg.get("last_seq", -1)) > self.last_scan_seq.get(src, -1):
                self.end_pending[src] = int(msg["last_seq"])  # the end overtook scans in flight
            elif not self.held.get(src):
                self.fuser.end(src)
            else:
                self.end_pending[src] = int(msg["last_seq"])
        return []

    def tick(self, wall: float | None) -> list[dict]:
        """Live: scans that waited long enough for odometry go on without it."""
        out = []
        for sensor in self.held:
            out += self._release(sensor, wall)
        return out

    # -- outputs -----------------------------------------------------------------

    def frames(self, wall: float | None = None, flush: bool = False) -> list[Frame]:
        """The frames that are ready (all of them with flush), as detections messages."""
        for src, last in list(self.end_pending.items()):
            if self.last_scan_seq.get(src, -1) >= last and not self.held.get(src):
                self.fuser.end(src)
                del self.end_pending[src]
        ready = self.fuser.poll(wall if self.live else None, self._motion() if self.live else None, flush=flush)
        out = []
        ref = self.stages[self.reference]
        for at in range(0, len(ready), CLUSTER_BATCH):
            chunk = ready[at:at + CLUSTER_BATCH]
            for fr, people in zip(chunk, self._people_of_frames(chunk, self.p.clustering), strict=True):
                ref_pose = ref.pose_at(fr.t_ns) if ref.mobile else None
                out.append(Frame(detections_message(self.seq, fr, people, ref_pose), fr.acks))
                self.seq += 1
        return out

    @property
    def done(self) -> bool:
        """Every sensor's stream has ended and been fused."""
        return self.fuser.all_ended and not self.end_pending

    @property
    def dropped_late(self) -> int:
        return self.fuser.dropped_late

    # -- the work ----------------------------------------------------------------

    def _motion(self) -> tuple[np.ndarray, np.ndarray] | None:
        m = self.motion
        if m is None or not self.fuser.pending or abs(self.fuser.pending[0].t_ns - m[0]) > TRACKS_FRESH_NS:
            return None
        return m[1], m[2]

    def _release(self, sensor: str, wall: float | None) -> list[dict]:
        """A mobile sensor's held scans whose odometry is in (or will never come)."""
        held = self.held[sensor]
        if not held:
            return []
        st = self.stages[sensor]
        covered = self.odom_t.get(sensor)
        k = 0
        for msg, arrived in held:
            if sensor in self.odom_ended:
                pass
            elif covered is not None and covered >= st.t_ref(int(msg["stamp_ns"])):
                pass
            elif self.live and wall is not None and arrived is not None and wall - arrived >= ODOM_WAIT_S:
                pass
            else:
                break
            k += 1
        if not k:
            return []
        go, self.held[sensor] = held[:k], held[k:]
        return self._process(sensor, [m for m, _ in go], wall)

    def _process(self, sensor: str, msgs: list[dict], wall: float | None) -> list[dict]:
        stage = self.stages[sensor]
        out = []
        for sp, det, msg in self._detect(stage, msgs):
            out.append(messages.make(
                "foreground", "fusion", self.fg_seq[sensor], int(msg["stamp_ns"]), sensor=sensor,
                scan_seq=int(msg["seq"]), detector=stage.detector.name,
                points=messages.points_bytes(det.points), beams=messages.i32_bytes(det.beams),
                scores=messages.f32_bytes(det.scores),
            ))
            self.fg_seq[sensor] += 1
            self.fuser.add(sp, wall if self.live else None)
            self.last_scan_seq[sensor] = int(msg["seq"])
            self.scans += 1
        return out

    def _bad(self, stage: SensorStage, msg: dict, e: Exception) -> None:
        self.bad += 1
        self.report(f"fusion: {stage.id} scan {msg.get('seq')}: {e}")

    def _detect(self, stage: SensorStage, msgs: list[dict]) -> list[tuple[SensorPoints, Detection, dict]]:
        """One sensor's scan messages, in order: runs of one geometry go through the detector
        as one stack (a replay's scans all share one); a scan that does not fit is reported
        and left out. Any other exception is a bug and ends the service, nothing half done."""
        from .algorithms.foreground import ScanMismatch

        out: list[tuple[SensorPoints, Detection, dict]] = []
        run: list[tuple[dict, np.ndarray]] = []

        def flush() -> None:
            if not run:
                return
            first = run[0][0]
            try:
                done = stage.process_many([int(m["stamp_ns"]) for m, _ in run], np.stack([r for _, r in run]),
                                          float(first["angle_min"]), float(first["angle_increment"]),
                                          [int(m["seq"]) for m, _ in run])
                out.extend((sp, det, m) for (sp, det), (m, _) in zip(done, run, strict=True))
            except ScanMismatch:
                for m, r in run:  # find the bad one(s): scan by scan
                    try:
                        sp, det = stage.process(int(m["stamp_ns"]), r, float(m["angle_min"]),
                                                float(m["angle_increment"]), int(m["seq"]))
                        out.append((sp, det, m))
                    except ScanMismatch as e:
                        self._bad(stage, m, e)
            run.clear()

        geometry = None
        for msg in msgs:
            try:
                ranges = messages.f32_array(msg["ranges"])
                g = (float(msg["angle_min"]), float(msg["angle_increment"]), len(ranges))
                int(msg["stamp_ns"]), int(msg["seq"])
            except (KeyError, TypeError, ValueError) as e:
                self._bad(stage, msg, e)
                continue
            if g != geometry:
                flush()
                geometry = g
            run.append((msg, ranges))
        flush()
        return out


# ---------------------------------------------------------------- tracking


class FrameDetection(msgspec.Struct):
    """One detection of a `detections` message (schemas/detections.json), decoded with the
    fields the tracker reads of a people.Person (`prior` is the tracker's, not the wire's)."""

    x: float
    y: float
    score: float
    legs: list[tuple[float, float]] = []
    prior: int = -1
    leg_widths: list[float] = []


class FrameFreeSpace(msgspec.Struct):
    x: float
    y: float
    yaw: float
    angle_min: float
    angle_increment: float
    bins: int
    sensor: str = ""


class DetectionsFrame(msgspec.Struct):
    seq: int
    stamp_ns: int
    detections: list[FrameDetection]
    frame: int | None = None
    scan_seqs: dict[str, int] = {}
    free: list[FrameFreeSpace] = []
    free_ranges: bytes | None = None
    ref_pose: list[float] | None = None


# Decoded straight into the fields above, the fused points and the rest skipped unread:
# cheaper than a dict of every field and the Person objects made from it.
decode_detections = messages.typed_decoder(DetectionsFrame)


def free_of(msg: DetectionsFrame) -> list[FreeSpace]:
    from .algorithms.fusion import FreeSpace

    if not msg.free or msg.free_ranges is None:
        return []
    r = messages.f32_array(msg.free_ranges)
    out, k = [], 0
    for f in msg.free:
        n = f.bins
        if k + n > len(r):
            break
        out.append(FreeSpace(f.x, f.y, f.yaw, f.angle_min, f.angle_increment, r[k:k + n], f.sensor))
        k += n
    return out


# A track's floats are published at the resolution tracks.csv prints (io/csv_outputs.py:
# 4 decimals, 0.1 mm, 0.1 mm/s, 1e-4 rad), so the CSVs are what they were and a compact
# capture stores each as a whole number of 1e-4 (io/scan_layout.py). The tracker rounds a
# frame's outputs in one numpy call (Tracker(out_decimals=...)): per value in Python it
# cost the tracking service a quarter of its CPU.
TRACK_DECIMALS = 4


def track_dict(tr: TrackOut, ref_pose: list[float] | None) -> dict[str, Any]:
    from .algorithms.fusion import inverse_pose

    d: dict[str, Any] = {
        "id": tr.id, "x": tr.x, "y": tr.y, "vx": tr.vx, "vy": tr.vy, "heading": tr.heading, "state": tr.state,
        "age": tr.age, "hits": tr.hits, "coasting": tr.coasting,
        # legs: [x, y] pairs, written as msgpack arrays
        "legs": [[x, y] for x, y in tr.legs],
        "first_ns": tr.first_ns, "first_x": tr.first_x, "first_y": tr.first_y,
        "last_ns": tr.last_ns, "last_x": tr.last_x, "last_y": tr.last_y,
    }
    if ref_pose is not None:
        sx, sy = inverse_pose(np.array([[tr.x, tr.y]]), *ref_pose)[0]
        d["sx"], d["sy"] = round(float(sx), TRACK_DECIMALS) + 0.0, round(float(sy), TRACK_DECIMALS) + 0.0
    return d


class TrackingStage:
    """A detections frame (DetectionsFrame, decoded) -> its tracks message."""

    def __init__(self, params: Params):
        from .algorithms.fusion import visible
        from .algorithms.tracker import Tracker

        self.tracker = Tracker(params.tracking, params.clustering, out_decimals=TRACK_DECIMALS)
        self._visible = visible
        self.seq = 0
        self.tracks_now = 0

    def on_detections(self, msg: DetectionsFrame) -> dict[str, Any]:
        if msg.free and msg.free_ranges is not None:
            def vis(xy: np.ndarray) -> np.ndarray:  # the free space is unpacked only when asked
                return self._visible(free_of(msg), xy)
        else:
            vis = None
        out, ended = self.tracker.step(msg.stamp_ns, msg.detections, vis)
        tm = messages.make(
            "tracks", "tracking", self.seq, msg.stamp_ns, frame=self.seq if msg.frame is None else msg.frame,
            scan_seqs=msg.scan_seqs, tracks=[track_dict(t, msg.ref_pose) for t in out],
            ended=[int(t.id) for t in ended],
        )
        self.seq += 1
        self.tracks_now = len(out)
        return tm


# ---------------------------------------------------------------- events


class FrameTrack(msgspec.Struct):
    """What events need of one track of a `tracks` message (schemas/tracks.json); the
    first / last detection default to the frame's own position and time."""

    id: int
    x: float
    y: float
    heading: float
    state: str
    first_ns: int | None = None
    first_x: float | None = None
    first_y: float | None = None
    last_ns: int | None = None
    last_x: float | None = None
    last_y: float | None = None


class TracksFrame(msgspec.Struct):
    seq: int
    stamp_ns: int
    tracks: list[FrameTrack]
    frame: int = 0
    ended: list[int] = []


# Decoded straight into the fields above (the rest of a tracks message is skipped unread):
# a third of the cost of a dict of every field and copying what is needed out of it.
_decode = messages.typed_decoder(TracksFrame)


def decode_tracks(payload: bytes) -> TracksFrame:
    msg = _decode(payload)
    for t in msg.tracks:
        if None in (t.first_ns, t.first_x, t.first_y, t.last_ns, t.last_x, t.last_y):
            # without its first / last detection a track stands for them itself, at this frame
            t.first_ns, t.last_ns = (msg.stamp_ns if v is None else v for v in (t.first_ns, t.last_ns))
            t.first_x, t.last_x = (t.x if v is None else v for v in (t.first_x, t.last_x))
            t.first_y, t.last_y = (t.y if v is None else v for v in (t.first_y, t.last_y))
    return msg


def event_message(seq: int, e: Event) -> dict[str, Any]:
    return messages.make("event", "events", seq, e.t_ns, track_id=e.track_id, event=e.event, x=float(e.x),
                         y=float(e.y), angle=float(e.angle), portal=e.portal, frame=int(e.frame))


class EventsStage:
    """A tracks frame (TracksFrame, decoded) -> its event messages; at the
    end of a finite input, `flush` ends the tracks still alive (their exits)."""

    def __init__(self, portals: Iterable[Any], params: Any):
        self.detector = EventDetector(portals, params)
        self.seq = 0

    def on_tracks(self, msg: TracksFrame) -> list[dict[str, Any]]:
        return self._messages(self.detector.frame(msg.stamp_ns, msg.tracks, msg.ended, msg.frame))

    def flush(self) -> list[dict[str, Any]]:
        return self._messages(self.detector.flush())

    def _messages(self, events: list[Event]) -> list[dict[str, Any]]:
        out = [event_message(self.seq + k, e) for k, e in enumerate(events)]
        self.seq += len(out)
        return out


# ---------------------------------------------------------------- follower


class FollowTrack(msgspec.Struct):
    """What the follower reads of one track of a `tracks` message."""

    id: int
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    sx: float | None = None
    sy: float | None = None


class FollowTracks(msgspec.Struct):
    seq: int
    stamp_ns: int
    tracks: list[FollowTrack]
    frame: int = 0


class ObstacleFrame(msgspec.Struct):
    """What the follower reads of a `detections` message: the free space (the nearest return
    per 1 degree bin of each sensor's scan, walls included) and the reference sensor's pose."""

    seq: int
    stamp_ns: int
    free: list[FrameFreeSpace] = []
    free_ranges: bytes | None = None
    ref_pose: list[float] | None = None
    detections: list[FrameDetection] = []


decode_follow_tracks = messages.typed_decoder(FollowTracks)
decode_obstacles = messages.typed_decoder(ObstacleFrame)

Pose = tuple[float, float, float]


def obstacle_points(msg: ObstacleFrame, sensor: str) -> np.ndarray | None:
    """The sensor's free-space returns of a frame as (N, 2) points in its own frame (None: the
    frame has no free space of it, e.g. while its background model is still learning). Bins
    are angles in the sensor frame already: no pose is involved."""
    if not msg.free or msg.free_ranges is None:
        return None
    r = messages.f32_array(msg.free_ranges)
    k = 0
    for f in msg.free:
        if f.sensor == sensor and k + f.bins <= len(r):
            ranges = r[k:k + f.bins].astype(np.float64)
            a = f.angle_min + f.angle_increment * (np.arange(f.bins) + 0.5)  # the bin's middle
            ok = np.isfinite(ranges)
            return np.column_stack([ranges[ok] * np.cos(a[ok]), ranges[ok] * np.sin(a[ok])])
        k += f.bins
    return None


class FollowerStage:
    """Tracks (and the detections frame of the same stamp, for the obstacles) -> per frame one
    `target` and one `cmd` message (algorithms/follower.py).

    Tracks are in the site frame: for a mobile reference sensor the tracks carry its own frame
    (sx, sy) and the detections its pose (ref_pose); a fixed one's pose is `fixed_pose` (its
    calibrated pose: the site frame is its frame when that is the origin). The obstacles are
    the reference sensor's free space in the detections of the same frame. `live=False` (--fast,
    Chain) waits for those detections, so a run gives the same commands whatever order the two
    streams arrive in; live, a frame goes out at once with the latest obstacles there are.
    """

    def __init__(self, params: Any, reference: str, fixed_pose: Pose | None, target_id: int | None = None,
                 live: bool = False, features: Callable[[int, list], list] | None = None):
        from .algorithms.follower import Follower

        self.follower = Follower(params, target_id)
        self.features = features  # (stamp, track views) -> the views with their appearance (vision)
        self.reference = reference
        self.fixed_pose = fixed_pose
        self.live = live
        self.seq = 0
        self.pending: list[FollowTracks] = []
        # per frame: obstacle points, the reference pose, the person detections (site frame:
        # follower.person_rows)
        self.obstacles: dict[int, tuple[np.ndarray | None, Pose | None, np.ndarray | None]] = {}
        self.latest: tuple[np.ndarray | None, Pose | None, np.ndarray | None] = (None, None, None)
        self.newest_detections = -(1 << 62)  # stamp of the latest detections frame
        self.detections_ended = False
        self.held = 0  # frames with a target

    def on_detections(self, msg: ObstacleFrame) -> list[tuple[int, list[dict]]]:
        pose = tuple(msg.ref_pose) if msg.ref_pose is not None and len(msg.ref_pose) == 3 else None
        from .algorithms.follower import person_rows

        people = person_rows(np.array([[d.x, d.y] for d in msg.detections]), np.array([d.score for d in msg.detections]),
                             [d.leg_widths for d in msg.detections])
        entry = (obstacle_points(msg, self.reference), pose, people)
        self.obstacles[msg.stamp_ns] = entry
        self.latest = entry
        self.newest_detections = max(self.newest_detections, msg.stamp_ns)
        return self._ready()

    def on_tracks(self, msg: FollowTracks) -> list[tuple[int, list[dict]]]:
        """-> (tracks seq, its messages) of each frame now done (acknowledge the seq then)."""
        self.pending.append(msg)
        return self._ready()

    def end_detections(self) -> list[tuple[int, list[dict]]]:
        self.detections_ended = True
        return self._ready()

    def flush(self) -> list[tuple[int, list[dict]]]:
        """End of input: frames still waiting for their detections go with none."""
        self.detections_ended = True
        return self._ready()

    def _ready(self) -> list[tuple[int, list[dict]]]:
        out = []
        while self.pending:
            tm = self.pending[0]
            entry = self.obstacles.get(tm.stamp_ns)
            if entry is None:
                if not (self.live or self.detections_ended or self.newest_detections > tm.stamp_ns):
                    break  # its detections are still on the way
                entry = self.latest if self.live else (None, None, None)
            self.pending.pop(0)
            for t in [t for t in self.obstacles if t <= tm.stamp_ns]:
                del self.obstacles[t]
            out.append((tm.seq, self._frame(tm, *entry)))
        return out

    def _frame(self, tm: FollowTracks, obstacles: np.ndarray | None, ref_pose: Pose | None,
               people: np.ndarray | None) -> list[dict]:
        from .algorithms.follower import TrackView

        pose = self.fixed_pose if self.fixed_pose is not None else ref_pose
        views = []
        for t in tm.tracks:
            if self.fixed_pose is None and t.sx is not None and t.sy is not None:
                sx, sy = t.sx, t.sy
            elif pose is not None:
                c, s = math.cos(pose[2]), math.sin(pose[2])
                dx, dy = t.x - pose[0], t.y - pose[1]
                sx, sy = c * dx + s * dy, -s * dx + c * dy
            else:
                continue  # a mobile sensor's track without its own-frame position: nowhere to put it
            yaw = pose[2] if pose is not None else 0.0
            c, s = math.cos(yaw), math.sin(yaw)
            views.append(TrackView(int(t.id), float(sx), float(sy), c * t.vx + s * t.vy, -s * t.vx + c * t.vy))
        pts = obstacles if obstacles is not None else np.zeros((0, 2))
        if self.features is not None:
            views = self.features(tm.stamp_ns, views)
        rivals = None  # the frame's person detections in the sensor frame: rivals for the target's identity
        if people is not None and pose is not None:
            from .algorithms.fusion import inverse_pose

            rivals = np.column_stack([inverse_pose(people[:, :2], *pose), people[:, 2:]])
        cmd = self.follower.step(tm.stamp_ns, views, pts, pose, people=rivals)
        held = cmd.target_id is not None
        self.held += held
        target: dict[str, Any] = {"frame": tm.frame, "state": cmd.state}
        if held:
            target.update(track_id=int(cmd.target_id), range=round(cmd.range_m, TRACK_DECIMALS) + 0.0,
                          bearing=round(cmd.bearing_rad, TRACK_DECIMALS) + 0.0)
        c_fields: dict[str, Any] = {"frame": tm.frame, "v_mps": round(cmd.v_mps, TRACK_DECIMALS) + 0.0,
                                    "w_radps": round(cmd.w_radps, TRACK_DECIMALS) + 0.0}
        if held:
            c_fields["target_id"] = int(cmd.target_id)
        out = [messages.make("target", "follower", self.seq, tm.stamp_ns, **target),
               messages.make("cmd", "follower", self.seq, tm.stamp_ns, **c_fields)]
        self.seq += 1
        return out


def fixed_reference_pose(site: Any, report: Report = lambda _line: None) -> Pose | None:
    """The reference sensor's pose in the site frame as fusion uses it (its calibration, else
    the site file's pose, else the origin); None for a mobile reference (the frames carry it)."""
    from pathlib import Path

    from .io.calibration_file import CalibrationFileError, read_calibration

    ref = site.reference
    if ref.mobile:
        return None
    path = site.calibration_file
    if path is not None and Path(path).exists():
        try:
            c = read_calibration(path).sensors.get(ref.id)
        except CalibrationFileError as e:
            report(f"{e}; using the site file's pose of {ref.id}")
            c = None
        if c is not None:
            return (c.x, c.y, c.yaw)
    return (ref.pose.x, ref.pose.y, ref.pose.yaw) if ref.pose else (0.0, 0.0, 0.0)
