"""The site file (TOML): one typed place that reads, checks and resolves it.

Everything the services know about a site comes from here. A bad site file is a
`SiteError` whose text is one line naming the file and what is wrong; the CLI
prints it and exits with status 2 before anything starts.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class SiteError(Exception):
    """A site file that cannot be used; str() is the one-line message for the user."""


@dataclass(frozen=True)
class SensorModel:
    name: str
    beams: int
    angle_min_deg: float
    angle_increment_deg: float
    range_max_m: float
    units: str  # "mm" or "m" for text logs; "auto" picks by line form


SENSOR_MODELS: dict[str, SensorModel] = {
    "sick_lms1xx": SensorModel("sick_lms1xx", 1081, -135.0, 0.25, 20.0, "mm"),
    "hokuyo_utm30lx": SensorModel("hokuyo_utm30lx", 721, -90.0, 0.25, 30.0, "auto"),
    "laserscan": SensorModel("laserscan", 0, 0.0, 0.0, 0.0, "m"),
}

DETECTORS = ("background", "segments")
# Service names of the graph: a sensor id may not take one (each sensor's driver or replayer is a service named by its id).
RESERVED_NAMES = ("recorder", "timesync", "fusion", "tracking", "events", "supervisor", "follower")


@dataclass(frozen=True)
class Pose:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True)
class Sensor:
    id: str
    model: str
    source: str  # as written: file:PATH | rosbag:PATH | tcp://HOST:PORT | serial://DEV | sim | mcap:PATH
    kind: str  # "file" | "rosbag" | "tcp" | "serial" | "sim" | "mcap"
    path: Path | None  # resolved path for file-like sources
    host: str | None
    port: int | None
    pose: Pose | None
    beams: int
    angle_min: float  # radians
    angle_increment: float  # radians
    range_max: float
    units: str
    topic: str | None = None
    odom_topic: str | None = None
    base_frame: str = "base_link"
    protocol: str = "cola-a"
    detector: str = "background"
    fmt: str | None = None  # "carmen" to read a CARMEN log with file:

    @property
    def mobile(self) -> bool:
        return self.odom_topic is not None

    @property
    def live(self) -> bool:
        return self.kind in ("tcp", "serial")

    @property
    def recorded(self) -> bool:
        return self.kind in ("file", "rosbag", "mcap")


@dataclass(frozen=True)
class Portal:
    name: str
    polygon: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class BusConfig:
    """Zenoh settings. `endpoint` is where the supervisor listens and every service connects."""

    mode: str = "peer"
    endpoint: str = "tcp/127.0.0.1:7447"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: Path | None = None


@dataclass(frozen=True)
class RecorderConfig:
    flush_s: float = 1.0
    rotate_mb: float = 1024.0
    rotate_s: float = 3600.0
    retention_files: int = 0  # 0 keeps all


@dataclass(frozen=True)
class Site:
    name: str
    path: Path | None
    folder: Path
    sensors: tuple[Sensor, ...]
    portals: tuple[Portal, ...] = ()
    calibration_file: Path | None = None
    bus: BusConfig = field(default_factory=BusConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    sections: dict[str, Any] = field(default_factory=dict)  # raw tables for stage parameters

    @property
    def reference(self) -> Sensor:
        return self.sensors[0]

    def sensor(self, sensor_id: str) -> Sensor:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise KeyError(sensor_id)

    def params(self, section: str) -> dict[str, Any]:
        """Parameters of a stage (e.g. [tracking]) as a plain dict, empty when absent."""
        value = self.sections.get(section, {})
        return dict(value) if isinstance(value, dict) else {}


def load_site(path: str | Path, check_files: bool = True) -> Site:
    """Read and check a site file. Raises SiteError with a one-line message."""
    p = Path(path)
    if not p.exists():
        raise SiteError(f"{p}: site file not found")
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SiteError(f"{p}: invalid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SiteError(f"{p}: unreadable site file: {e}") from None
    return parse_site(raw, p, check_files=check_files)


def parse_site(raw: dict[str, Any], path: Path | None, check_files: bool = True) -> Site:
    where = str(path) if path else "<site>"
    folder = path.resolve().parent if path else Path.cwd()

    def fail(msg: str) -> SiteError:
        return SiteError(f"{where}: {msg}")

    site_tab = raw.get("site")
    if not isinstance(site_tab, dict) or not isinstance(site_tab.get("name"), str) or not site_tab["name"]:
        raise fail("missing [site] name")
    name = site_tab["name"]
    if not all(c.isalnum() or c in "-_" for c in name):
        raise fail(f"site name {name!r} may only hold letters, digits, '-' and '_' (it is used in bus keys)")

    sensors_raw = raw.get("sensor")
    if not isinstance(sensors_raw, list) or not sensors_raw:
        raise fail("no [[sensor]] defined")
    sensors = []
    seen: set[str] = set()
    for i, s in enumerate(sensors_raw):
        sensors.append(_parse_sensor(s, i, folder, fail, check_files))
        if sensors[-1].id in seen:
            raise fail(f"sensor id {sensors[-1].id!r} is used twice")
        seen.add(sensors[-1].id)

    portals = []
    for i, prt in enumerate(raw.get("portal", []) or []):
        if not isinstance(prt, dict) or "name" not in prt or "polygon" not in prt:
            raise fail(f"portal #{i + 1} needs name and polygon")
        try:
            poly = tuple((float(a), float(b)) for a, b in prt["polygon"])
        except (TypeError, ValueError):
            raise fail(f"portal {prt.get('name')!r}: polygon must be a list of [x, y] pairs") from None
        if len(poly) < 3:
            raise fail(f"portal {prt['name']!r}: polygon needs at least 3 points")
        portals.append(Portal(str(prt["name"]), poly))

    cal_tab = raw.get("calibration", {}) or {}
    cal_file = folder / cal_tab["file"] if isinstance(cal_tab, dict) and "file" in cal_tab else None

    bus_tab = raw.get("bus", {}) or {}
    try:
        bus = BusConfig(
            mode=str(bus_tab.get("mode", "peer")),
            endpoint=str(bus_tab.get("endpoint", BusConfig.endpoint)),
            connect=tuple(bus_tab.get("connect", ())),
            listen=tuple(bus_tab.get("listen", ())),
            multicast_scouting=bool(bus_tab.get("multicast_scouting", False)),
            config_file=(folder / bus_tab["config_file"]) if "config_file" in bus_tab else None,
        )
    except (TypeError, ValueError) as e:
        raise fail(f"[bus]: {e}") from None
    if bus.mode not in ("peer", "client", "router"):
        raise fail(f"[bus] mode {bus.mode!r}: expected peer, client or router")

    rec_tab = raw.get("recorder", {}) or {}
    try:
        recorder = RecorderConfig(
            flush_s=float(rec_tab.get("flush_s", 1.0)),
            rotate_mb=float(rec_tab.get("rotate_mb", 1024.0)),
            rotate_s=float(rec_tab.get("rotate_s", 3600.0)),
            retention_files=int(rec_tab.get("retention_files", 0)),
        )
    except (TypeError, ValueError) as e:
        raise fail(f"[recorder]: {e}") from None

    return Site(
        name=name,
        path=path.resolve() if path else None,
        folder=folder,
        sensors=tuple(sensors),
        portals=tuple(portals),
        calibration_file=cal_file,
        bus=bus,
        recorder=recorder,
        sections={k: v for k, v in raw.items() if k not in ("site", "sensor", "portal")},
    )


def _parse_sensor(s: Any, i: int, folder: Path, fail, check_files: bool) -> Sensor:
    if not isinstance(s, dict):
        raise fail(f"sensor #{i + 1} is not a table")
    sid = s.get("id")
    if not isinstance(sid, str) or not sid or not all(c.isalnum() or c in "-_" for c in sid):
        raise fail(f"sensor #{i + 1}: id must be a non-empty word of letters, digits, '-' or '_'")
    if sid in RESERVED_NAMES:
        raise fail(f"sensor {sid!r}: that id is the name of a service; choose another")
    model_name = s.get("model")
    if model_name not in SENSOR_MODELS:
        raise fail(f"sensor {sid!r}: unknown sensor model {model_name!r} (expected one of {', '.join(SENSOR_MODELS)})")
    model = SENSOR_MODELS[model_name]
    source = s.get("source")
    if not isinstance(source, str) or not source:
        raise fail(f"sensor {sid!r}: missing source")

    kind, path, host, port = _parse_source(source, sid, folder, fail)
    if check_files and kind in ("file", "rosbag", "mcap") and not path.exists():
        raise fail(f"sensor {sid!r}: source file not found: {path}")
    if kind == "rosbag" and not s.get("topic"):
        raise fail(f"sensor {sid!r}: a rosbag source needs topic")

    pose = None
    if "pose" in s:
        try:
            pose = Pose(float(s["pose"].get("x", 0.0)), float(s["pose"].get("y", 0.0)), float(s["pose"].get("yaw", 0.0)))
        except (AttributeError, TypeError, ValueError):
            raise fail(f"sensor {sid!r}: pose must be {{ x = .., y = .., yaw = .. }}") from None
    elif i == 0:
        pose = Pose()

    try:
        beams = int(s.get("beams", model.beams))
        angle_min = math.radians(float(s.get("angle_min_deg", model.angle_min_deg)))
        angle_inc = math.radians(float(s.get("angle_increment_deg", model.angle_increment_deg)))
        range_max = float(s.get("range_max", model.range_max_m))
    except (TypeError, ValueError) as e:
        raise fail(f"sensor {sid!r}: {e}") from None
    units = str(s.get("units", model.units))
    if units not in ("mm", "m", "auto"):
        raise fail(f"sensor {sid!r}: units {units!r}: expected mm or m")
    protocol = str(s.get("protocol", "cola-a"))
    if protocol not in ("cola-a", "cola-b"):
        raise fail(f"sensor {sid!r}: protocol {protocol!r}: expected cola-a or cola-b")
    odom_topic = s.get("odom_topic")
    detector = str(s.get("detector", "segments" if odom_topic else "background"))
    if detector not in DETECTORS:
        raise fail(f"sensor {sid!r}: detector {detector!r}: expected one of {', '.join(DETECTORS)}")
    fmt = s.get("format")
    if fmt is None and path is not None and kind == "file" and (".log" in path.name or path.name.endswith(".clf")):
        fmt = "carmen"
    return Sensor(
        id=sid,
        model=model_name,
        source=source,
        kind=kind,
        path=path,
        host=host,
        port=port,
        pose=pose,
        beams=beams,
        angle_min=angle_min,
        angle_increment=angle_inc,
        range_max=range_max,
        units=units,
        topic=s.get("topic"),
        odom_topic=odom_topic,
        base_frame=str(s.get("base_frame", "base_link")).lstrip("/"),
        protocol=protocol,
        detector=detector,
        fmt=fmt,
    )


def _parse_source(source: str, sid: str, folder: Path, fail):
    if source == "sim":
        return "sim", None, None, None
    for prefix, kind in (("file:", "file"), ("rosbag:", "rosbag"), ("mcap:", "mcap")):
        if source.startswith(prefix):
            rel = source[len(prefix):]
            if not rel:
                raise fail(f"sensor {sid!r}: empty path in source {source!r}")
            return kind, (folder / rel).resolve(), None, None
    if source.startswith("tcp://"):
        hostport = source[len("tcp://"):]
        host, _, port = hostport.rpartition(":")
        if not host or not port.isdigit():
            raise fail(f"sensor {sid!r}: source {source!r}: expected tcp://HOST:PORT")
        return "tcp", None, host, int(port)
    if source.startswith("serial://"):
        dev = source[len("serial://"):]
        if not dev:
            raise fail(f"sensor {sid!r}: source {source!r}: expected serial://DEVICE")
        return "serial", Path(dev), None, None
    raise fail(f"sensor {sid!r}: source {source!r}: expected file:PATH, rosbag:PATH, mcap:PATH, tcp://HOST:PORT, serial://DEVICE or sim")
