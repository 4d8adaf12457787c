"""Foxglove channels: transforms and people mirrored live, scans derived at export time.

Beside the msgpack channels (the record of the bus), the recorder writes JSON
channels with Foxglove's well-known schemas:

    foxglove/tf              foxglove.FrameTransform  site -> <sensor>, from the site file's poses
                                                    and from every calibration message
    foxglove/people          foxglove.SceneUpdate   a cylinder and an id label per track
    foxglove/scan/<sensor>   foxglove.LaserScan     frame_id = sensor id, ranges in metres; only
                                                    with `[recorder] foxglove_scan_hz` > 0

and `peopleflow export CAPTURE --foxglove OUT.mcap` (`export_foxglove`) writes all
three from any capture, old or compact, into a file of their own: every scan as a
LaserScan, at the capture's log times. A recorded scan mirror was 8-11% of a capture
of the simulated hall (zstd 1-3; 5 Hz of JSON per sensor, ~2,200 B a SICK scan after
zstd) for data the capture already holds, so by default the recorder mirrors no scans
(`foxglove_scan_hz = 0`; a rate, e.g. 5, mirrors at most that many per sensor and
second, by message stamp). Transforms and people stay (2.4% of a default capture: a
scene of the hall's tracks is ~140 B after zstd), so a capture opened as it is still
shows who was where (tools/bench_capture_size.py); a compact capture
(`[recorder] compact = true`) has no Foxglove channel at all, and `export --foxglove`
derives all three from its scans, tracks, calibration and attached site file.

(The topics never end in `/<sensor-id>/scan`: that suffix is the contract's
scan channel.) The LaserScan pose is the identity because the scan sits in its
sensor's own frame and foxglove/tf places that frame in the site; transforms
carry timestamp 0 so they hold for every time in the file, and they are
written again at the start of every rotated file. A scan's timestamp is its
stamp_ns plus the sensor's clock offset when a calibration gave one (so
sensors line up on the reference clock).

JSON has no NaN and the schema wants numbers: a beam without a return is 0 in
ranges (the SICK's own convention; Foxglove draws it at the sensor's origin).

Cost: the ranges go through a lookup table of millimetre texts (one numpy
gather of fixed-width entries padded with JSON whitespace: ~30 us a scan here,
the same as orjson's numpy path, which needs no new dependency this way); the
JSON is ~8.6 kB a scan and its zstd compression costs about twice that again,
so one mirrored scan costs ~3x a recorded one in the recorder: another reason to
leave it to the export.

The JSON Schemas below are compact descriptions of the Foxglove message
definitions, enough for Foxglove, which recognises the schema by name.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .mcap_writer import LIBRARY, CaptureWriter, ChannelSpec, McapFile
from .scan_layout import scan_ranges

if TYPE_CHECKING:
    from .capture import CaptureStats

ROOT_FRAME = "site"
TOPIC_SCAN = "foxglove/scan/{sensor}"
TOPIC_TF = "foxglove/tf"
TOPIC_PEOPLE = "foxglove/people"

# --- compact JSON Schemas of the Foxglove messages used here ---

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_POSE = {"title": "foxglove.Pose", "type": "object", "properties": {"position": _VEC3, "orientation": _QUAT},
         "required": ["position", "orientation"]}
_COLOR = {"title": "foxglove.Color", "type": "object",
          "properties": {k: {"type": "number"} for k in "rgba"}, "required": list("rgba")}
_NUMBERS = {"type": "array", "items": {"type": "number"}}

LASER_SCAN_SCHEMA = {
    "title": "foxglove.LaserScan",
    "description": "A single scan from a planar laser range-finder",
    "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
        "start_angle": {"type": "number"}, "end_angle": {"type": "number"},
        "ranges": _NUMBERS, "intensities": _NUMBERS,
    },
    "required": ["timestamp", "frame_id", "pose", "start_angle", "end_angle", "ranges", "intensities"],
}
FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
_PRIM = {"pose": _POSE, "color": _COLOR}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {
            "title": "foxglove.SceneEntityDeletion", "type": "object",
            "properties": {"timestamp": _TIME, "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
                           "id": {"type": "string"}},
            "required": ["timestamp", "type", "id"]}},
        "entities": {"type": "array", "items": {
            "title": "foxglove.SceneEntity", "type": "object",
            "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "cylinders": {"type": "array", "items": {
                    "title": "foxglove.CylinderPrimitive", "type": "object",
                    "properties": {**_PRIM, "size": _VEC3, "bottom_scale": {"type": "number"},
                                   "top_scale": {"type": "number"}}}},
                "cubes": {"type": "array", "items": {
                    "title": "foxglove.CubePrimitive", "type": "object", "properties": {**_PRIM, "size": _VEC3}}},
                "texts": {"type": "array", "items": {
                    "title": "foxglove.TextPrimitive", "type": "object",
                    "properties": {**_PRIM, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                                   "scale_invariant": {"type": "boolean"}, "text": {"type": "string"}}}},
            },
            "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked"]}},
    },
    "required": ["deletions", "entities"],
}


def _spec(topic: str, schema: dict[str, Any]) -> ChannelSpec:
    return ChannelSpec(topic, "json", schema["title"], "jsonschema", json.dumps(schema, indent=1).encode("utf-8"))


def _time(ns: int) -> dict[str, int]:
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _quat_yaw(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


# --- LaserScan ranges through a lookup table of millimetre texts ---

_ENTRY = 8  # "65.535, ": the widest entry, one uint64 per entry
_MAX_MM = 65535
_table: np.ndarray | None = None


def _range_table() -> np.ndarray:
    global _table
    if _table is None:
        texts = []
        for mm in range(_MAX_MM + 1):
            whole, frac = divmod(mm, 1000)
            t = f"{whole}.{frac:03d}".rstrip("0").rstrip(".") if frac else str(whole)
            texts.append((t + ",").ljust(_ENTRY).encode())
        texts.append(b"0,".ljust(_ENTRY))  # no return
        _table = np.frombuffer(b"".join(texts), dtype=np.uint64).copy()
    return _table


def ranges_json(ranges: np.ndarray) -> bytes:
    """`[r0,r1,...]` in metres to the millimetre, 0 for NaN / beyond 65.535 m (JSON whitespace pads)."""
    table = _range_table()
    r = np.asarray(ranges, dtype=np.float32)
    if r.size == 0:
        return b"[]"
    q = np.rint(r * np.float32(1000.0))
    # fmin/fmax ignore NaN, so NaN and anything too far map to the no-return entry, negatives to 0.
    np.fmin(q, np.float32(_MAX_MM + 1), out=q)
    np.fmax(q, np.float32(0.0), out=q)
    body = table[q.astype(np.intp)].tobytes().rstrip(b" ")
    return b"[" + body[:-1] + b"]"


def laser_scan_json(frame_id: str, stamp_ns: int, angle_min: float, angle_increment: float, ranges: np.ndarray) -> bytes:
    n = int(np.asarray(ranges).size)
    end = angle_min + angle_increment * max(0, n - 1)
    t = _time(stamp_ns)
    head = (
        '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":%s,'  # noqa: UP031 (JSON braces read better with %)
        '"pose":{"position":{"x":0,"y":0,"z":0},"orientation":{"x":0,"y":0,"z":0,"w":1}},'
        '"start_angle":%r,"end_angle":%r,"intensities":[],"ranges":'
        % (t["sec"], t["nsec"], json.dumps(frame_id), float(angle_min), float(end))
    )
    return head.encode() + ranges_json(ranges) + b"}"


def frame_transform_json(parent: str, child: str, x: float, y: float, yaw: float, stamp_ns: int = 0) -> bytes:
    return json.dumps({
        "timestamp": _time(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
        "translation": {"x": float(x), "y": float(y), "z": 0.0}, "rotation": _quat_yaw(float(yaw)),
    }, separators=(",", ":")).encode()


_PALETTE = [(0.90, 0.30, 0.24), (0.18, 0.55, 0.80), (0.20, 0.68, 0.38), (0.95, 0.61, 0.07),
            (0.56, 0.27, 0.68), (0.10, 0.74, 0.61), (0.83, 0.33, 0.60), (0.50, 0.55, 0.55)]


def _color_json(r: float, g: float, b: float, a: float) -> str:
    return '{"r":%.2f,"g":%.2f,"b":%.2f,"a":%.2f}' % (r, g, b, a)  # noqa: UP031


# per palette entry: (walking, standing) colour, formatted once
_COLORS = [(_color_json(r, g, b, 0.85), _color_json(r, g, b, 0.5)) for r, g, b in _PALETTE]
_STATES = {s: json.dumps(s) for s in ("walk", "stop", "")}


_ENTITY = (
    '{"timestamp":%s,"frame_id":%s,"id":"track-%d","lifetime":{"sec":0,"nsec":0},"frame_locked":false,'
    '"metadata":[{"key":"state","value":%s}],'
    # every primitive list present, even empty: viewers need not guess defaults
    '"arrows":[],"cubes":[],"spheres":[],"lines":[],"triangles":[],"models":[],'
    '"cylinders":[{"pose":{"position":{"x":%.4f,"y":%.4f,"z":0.85},"orientation":{"x":0,"y":0,"z":%.6f,"w":%.6f}},'
    '"size":{"x":0.45,"y":0.45,"z":1.7},"bottom_scale":1,"top_scale":1,"color":%s}],'
    '"texts":[{"pose":{"position":{"x":%.4f,"y":%.4f,"z":1.9},"orientation":{"x":0,"y":0,"z":0,"w":1}},'
    '"billboard":true,"font_size":14,"scale_invariant":true,"color":{"r":1,"g":1,"b":1,"a":1},"text":"%d"}]}'
)


def scene_update_json(tracks: list[dict[str, Any]], stamp_ns: int, frame_id: str = ROOT_FRAME) -> bytes:
    """Every frame replaces the whole scene: delete all, then one entity (cylinder + id text) per track.

    Formatted as text, not through json.dumps of nested dicts (10x faster; it runs per fused frame).
    """
    t = _time(stamp_ns)
    ts = '{"sec":%d,"nsec":%d}' % (t["sec"], t["nsec"])  # noqa: UP031 (JSON braces read better with %)
    fid = json.dumps(frame_id)
    ents = []
    isfinite = math.isfinite
    for tr in tracks:
        tid = int(tr["id"])
        x, y = float(tr["x"]), float(tr["y"])
        if not (isfinite(x) and isfinite(y)):
            continue
        heading = tr.get("heading", 0.0) or 0.0
        if not isfinite(heading):
            heading = 0.0
        state = tr.get("state", "")
        state_json = _STATES.get(state) or json.dumps(str(state))
        walking, standing = _COLORS[tid % len(_COLORS)]
        ents.append(_ENTITY % (ts, fid, tid, state_json, x, y, math.sin(heading / 2.0), math.cos(heading / 2.0),
                               walking if state == "walk" else standing, x, y, tid))
    return ('{"deletions":[{"timestamp":%s,"type":1,"id":""}],"entities":[%s]}' % (ts, ",".join(ents))).encode()  # noqa: UP031 (JSON braces read better with %)


class FoxgloveMirror:
    """Writes the Foxglove channels into a CaptureWriter from the bus messages the recorder sees.

    Feed it decoded messages: `on_scan(msg, log_time_ns)`, `on_calibration`,
    `on_tracks`; pass `on_new_file` as the writer's on_new_file hook (or call it)
    so transforms are repeated in each rotated file.
    """

    def __init__(self, writer: CaptureWriter | None = None, poses: dict[str, tuple[float, float, float]] | None = None,
                 scan_hz: float | None = None, root_frame: str = ROOT_FRAME, clock: Callable[[], int] | None = None):
        self.writer = writer
        self.root = root_frame
        # scan_hz: None mirrors every scan, 0 none, a rate at most that many per sensor and second
        self.scans = scan_hz is None or scan_hz > 0
        self.min_interval_ns = int(1e9 / scan_hz) if scan_hz is not None and scan_hz > 0 else 0
        self.poses: dict[str, tuple[float, float, float]] = dict(poses or {})
        self.offsets_ns: dict[str, int] = {}
        self._last_scan: dict[str, int] = {}
        self._scan_specs: dict[str, ChannelSpec] = {}
        self._tf_spec = _spec(TOPIC_TF, FRAME_TRANSFORM_SCHEMA)
        self._people_spec = _spec(TOPIC_PEOPLE, SCENE_UPDATE_SCHEMA)
        self._last_log = 0
        self.counts = {"scans": 0, "skipped_scans": 0, "transforms": 0, "scenes": 0}

    def attach(self, writer: CaptureWriter | McapSink, log_time_ns: int = 0) -> None:
        self.writer = writer
        self.write_transforms(log_time_ns or self._last_log)

    def on_new_file(self, writer: CaptureWriter) -> None:
        self.writer = writer
        self.write_transforms(self._last_log)

    def write_transforms(self, log_time_ns: int) -> None:
        if self.writer is None:
            return
        log_time_ns = log_time_ns or time.time_ns()  # before any message: now, not the epoch
        for sensor, (x, y, yaw) in self.poses.items():
            self.writer.write(TOPIC_TF, frame_transform_json(self.root, sensor, x, y, yaw), log_time_ns, 0, self._tf_spec)
            self.counts["transforms"] += 1

    def on_scan(self, msg: dict[str, Any], log_time_ns: int) -> bool:
        """Mirror one scan (subject to the rate limit); True if written."""
        self._last_log = log_time_ns
        if not self.scans:
            return False
        sensor = str(msg["sensor"])
        stamp = int(msg["stamp_ns"])
        if self.min_interval_ns:
            last = self._last_scan.get(sensor)
            # A stamp that jumps back (replay restarted, clock reset) starts the limiter again.
            if last is not None and 0 <= stamp - last < self.min_interval_ns:
                self.counts["skipped_scans"] += 1
                return False
        self._last_scan[sensor] = stamp
        spec = self._scan_specs.get(sensor)
        if spec is None:
            spec = self._scan_specs[sensor] = _spec(TOPIC_SCAN.format(sensor=sensor), LASER_SCAN_SCHEMA)
        ranges = scan_ranges(msg)  # a bus scan, or a compact capture record
        data = laser_scan_json(sensor, stamp + self.offsets_ns.get(sensor, 0), float(msg["angle_min"]),
                               float(msg["angle_increment"]), ranges)
        assert self.writer is not None
        self.writer.write(spec.topic, data, log_time_ns, stamp, spec)
        self.counts["scans"] += 1
        return True

    def on_calibration(self, msg: dict[str, Any], log_time_ns: int) -> None:
        self._last_log = log_time_ns
        for sensor, cal in (msg.get("sensors") or {}).items():
            self.poses[str(sensor)] = (float(cal["x"]), float(cal["y"]), float(cal["yaw"]))
            self.offsets_ns[str(sensor)] = int(round(float(cal.get("time_offset_ms", 0.0)) * 1e6))
        self.write_transforms(log_time_ns)

    def on_tracks(self, msg: dict[str, Any], log_time_ns: int) -> None:
        self._last_log = log_time_ns
        assert self.writer is not None
        self.writer.write(TOPIC_PEOPLE, scene_update_json(msg.get("tracks") or [], int(msg["stamp_ns"]), self.root),
                          log_time_ns, int(msg["stamp_ns"]), self._people_spec)
        self.counts["scenes"] += 1


# --- derived at export time: `peopleflow export CAPTURE --foxglove OUT.mcap` ---


class McapSink:
    """One MCAP file written through the FoxgloveMirror's `write` (channels declared on first use)."""

    def __init__(self, path: Path, compression_level: int = 3, chunk_size: int = 1 << 20):
        self.path = Path(path)
        self.file = McapFile(self.path, chunk_size, compression_level, library=LIBRARY + "-export", threaded=True)
        self._ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self.messages = 0

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int = 0,
              spec: ChannelSpec | None = None) -> None:
        cid = self._ids.get(topic)
        if cid is None:
            spec = spec or ChannelSpec(topic, "json")
            sid = 0
            if spec.schema_name:
                sid = self._schema_ids.get(spec.schema_name, 0)
                if not sid:
                    sid = self._schema_ids[spec.schema_name] = self.file.add_schema(
                        spec.schema_name, spec.schema_encoding, spec.schema_data)
            cid = self._ids[topic] = self.file.add_channel(topic, spec.message_encoding, sid, dict(spec.metadata))
        self.file.add_message(cid, log_time_ns, max(0, publish_time_ns), data)
        self.messages += 1

    def close(self) -> None:
        self.file.close()

    def discard(self) -> None:
        """Give up the file (an export that failed leaves nothing half written)."""
        self.file.discard()
        self.path.unlink(missing_ok=True)


def export_foxglove(capture: str | Path, out: str | Path, poses: dict[str, tuple[float, float, float]] | None = None,
                    stats: CaptureStats | None = None, compression_level: int = 3) -> dict[str, int]:
    """Write a Foxglove-ready MCAP from any capture (float32 or compact scans, with or
    without mirror channels): every scan as foxglove.LaserScan, the transforms (the site
    file's poses, then each calibration message) and the people of every tracks message,
    at the log times of the capture. Returns the mirror's counts."""
    from .capture import read_capture

    mirror = FoxgloveMirror(None, poses, scan_hz=None)
    sink = McapSink(Path(out), compression_level)
    try:
        for _topic, msg, log in read_capture(capture, kinds=("scan", "calibration", "tracks"), stats=stats):
            if mirror.writer is None:
                mirror.attach(sink, log)
            kind = msg.get("kind")
            try:
                if kind == "scan":
                    mirror.on_scan(msg, log)
                elif kind == "tracks":
                    mirror.on_tracks(msg, log)
                elif kind == "calibration":
                    mirror.on_calibration(msg, log)
            except (KeyError, TypeError, ValueError, AttributeError):
                if stats is not None:
                    stats.bad += 1
        if mirror.writer is None:
            mirror.attach(sink, 1)
    except BaseException:
        sink.discard()
        raise
    sink.close()
    return dict(mirror.counts)
