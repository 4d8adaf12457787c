"""The one entry point to recorded laser data: replayers, calibration, inspect and tools read here.

- `read_sensor(sensor)`: the records of a site's recorded sensor (file: / rosbag:).
- `read_log(path, model=None)`: a bare file, its format sniffed (SICK CSV,
  Hokuyo text, CARMEN, ROS 1/2 bag).
- `sensor_static_pose(sensor)`: the laser's mount on its platform, when the log says.

All yield Scan (and, for mobile logs, Odom) records in time order; bad lines are
skipped, counted in `stats` and reported through `report(line)` as
`<path>:<1-based line>: <what>` (also kept, the first few, in stats.problems).
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Iterator
from pathlib import Path

from ..config import SENSOR_MODELS, Sensor
from ..errors import UserError
from . import carmen, hokuyo_text, rosbag, sick_csv
from .records import Odom, ReadStats, Scan, Transform
from .textlog import Report, open_text

FORMATS = ("sick_csv", "hokuyo_text", "carmen", "rosbag")
_CARMEN_WORDS = ("FLASER", "ROBOTLASER1", "PARAM", "ODOM", "RLASER", "LASER", "TRUEPOS", "SYNC", "NEFF",
                 "RAWLASER1", "ROBOTLASER2", "VERTEX_SE2", "EDGE_SE2")


class SourceError(UserError, ValueError):
    """A log that cannot be read as asked; str() is one line naming the file."""


def is_rosbag(path: Path) -> bool:
    """A ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml beside sqlite3/mcap files)."""
    if path.is_dir():
        return (path / "metadata.yaml").exists()
    if path.suffix == ".bag":
        return True
    try:
        with open(path, "rb") as f:
            return f.read(13) == b"#ROSBAG V2.0\n"
    except OSError:
        return False


def sniff_format(path: str | Path) -> str:
    """Which reader fits `path`: one of FORMATS. Raises SourceError when none does."""
    p = Path(path)
    if not p.exists():
        raise SourceError(f"{p}: file not found")
    if is_rosbag(p):
        return "rosbag"
    if zipfile.is_zipfile(p):
        return "carmen"
    try:
        with open_text(p) as f:
            for i, line in enumerate(f):
                s = line.strip()
                if not s:
                    continue
                word = s.split(None, 1)[0]
                if s.startswith("#") or word in _CARMEN_WORDS:
                    return "carmen"
                if ";" in s:
                    return "sick_csv"
                if word == "time" or word[:1].isdigit():
                    return "hokuyo_text"
                if i > 50:
                    break
    except OSError as e:
        raise SourceError(f"{p}: unreadable: {e.strerror or e}") from None
    raise SourceError(f"{p}: not a log format peopleflow knows (SICK CSV, Hokuyo text, CARMEN, ROS bag)")


def _model_reader(
    path: Path,
    fmt: str,
    model: str | None,
    report: Report | None,
    stats: ReadStats | None,
    label: str,
    beams: int | None = None,
    angle_min: float | None = None,
    angle_increment: float | None = None,
    range_max: float | None = None,
    units: str | None = None,
) -> Iterator[Scan | Odom]:
    """Text readers with model defaults unless overridden (a Sensor carries the overrides)."""
    if fmt == "sick_csv":
        m = SENSOR_MODELS["sick_lms1xx"]
    elif fmt == "hokuyo_text":
        m = SENSOR_MODELS["hokuyo_utm30lx"]
    else:
        m = None
    if model is not None and model in SENSOR_MODELS and SENSOR_MODELS[model].beams > 0:
        m = SENSOR_MODELS[model]
    if fmt == "carmen":
        return carmen.read_carmen(path, report=report, stats=stats, label=label)
    assert m is not None
    kw = dict(
        beams=beams if beams else m.beams,
        angle_min=angle_min if angle_min is not None else math.radians(m.angle_min_deg),
        angle_increment=angle_increment if angle_increment else math.radians(m.angle_increment_deg),
        range_max=range_max if range_max else m.range_max_m,
        report=report,
        stats=stats,
        label=label,
    )
    if fmt == "sick_csv":
        return sick_csv.read_sick_csv(path, **kw)
    return hokuyo_text.read_hokuyo_text(path, units=units or m.units, **kw)


def read_log(
    path: str | Path,
    model: str | None = None,
    report: Report | None = None,
    stats: ReadStats | None = None,
    topic: str | None = None,
) -> Iterator[Scan | Odom]:
    """Records of a bare log file, its format sniffed; `model` (sick_lms1xx | hokuyo_utm30lx)
    picks the text format and its geometry defaults. A bag needs `topic` unless it holds
    exactly one LaserScan topic. Raises SourceError (one line) when it cannot start."""
    p = Path(path)
    if model is not None and model not in SENSOR_MODELS:
        raise SourceError(f"unknown sensor model {model!r} (expected one of {', '.join(SENSOR_MODELS)})")
    fmt = sniff_format(p)
    if fmt == "rosbag":
        if topic is None:
            topics = rosbag.laserscan_topics(p)
            if len(topics) != 1:
                raise SourceError(
                    f"{p}: {len(topics)} LaserScan topics ({', '.join(topics) or 'none'}); name one with topic"
                )
            topic = topics[0]
        return _bag(p, topic, None, report, stats, str(p))
    if model == "sick_lms1xx" and fmt == "hokuyo_text":
        fmt = "sick_csv"  # a first field that looked like a Hokuyo stamp; the model says otherwise
    elif model == "hokuyo_utm30lx" and fmt == "sick_csv":
        fmt = "hokuyo_text"
    return _model_reader(p, fmt, model, report, stats, str(p))


def _bag(path: Path, topic: str, odom_topic: str | None, report, stats, label) -> Iterator[Scan | Odom]:
    try:
        it = rosbag.read_rosbag(path, topic, odom_topic, report=report, stats=stats, label=label)
        first = next(it, None)  # open the bag now, so a missing topic fails here, not mid-replay
    except rosbag.BagError as e:
        raise SourceError(str(e)) from None
    except Exception as e:  # noqa: BLE001 - rosbags raises its own errors for damaged bags
        raise SourceError(f"{path}: cannot read bag: {e}") from None

    def gen() -> Iterator[Scan | Odom]:
        if first is not None:
            yield first
            yield from it

    return gen()


def _label(sensor: Sensor) -> str:
    # reports name the file as the site file wrote it (`logs/SICK.csv:1234: ...`)
    _, _, rel = sensor.source.partition(":")
    return rel or str(sensor.path)


def read_sensor(
    sensor: Sensor, report: Report | None = None, stats: ReadStats | None = None
) -> Iterator[Scan | Odom]:
    """Time-ordered records of a recorded site sensor (source file: or rosbag:).

    Geometry: text logs take the sensor's angle_min / angle_increment / beams (model
    defaults plus the site's overrides); bags and CARMEN logs take theirs from the data.
    Raises SourceError (one line) when the source cannot start.
    """
    if sensor.path is None or sensor.kind not in ("file", "rosbag"):
        raise SourceError(f"sensor {sensor.id!r}: source {sensor.source!r} is not a recorded log (file: or rosbag:)")
    p = sensor.path
    if not p.exists():
        raise SourceError(f"{_label(sensor)}: file not found")
    label = _label(sensor)
    if sensor.kind == "rosbag" or (sensor.fmt != "carmen" and is_rosbag(p)):
        if not sensor.topic:
            raise SourceError(f"sensor {sensor.id!r}: a bag source needs topic")
        return _bag(p, sensor.topic, sensor.odom_topic, report, stats, label)
    if sensor.fmt == "carmen":
        fmt = "carmen"
    elif sensor.model == "sick_lms1xx":
        fmt = "sick_csv"
    elif sensor.model == "hokuyo_utm30lx":
        fmt = "hokuyo_text"
    else:
        fmt = sniff_format(p)
        if fmt == "rosbag":
            raise SourceError(f"sensor {sensor.id!r}: a bag source needs topic")
    return _model_reader(
        p, fmt, sensor.model, report, stats, label,
        beams=sensor.beams, angle_min=sensor.angle_min, angle_increment=sensor.angle_increment,
        range_max=sensor.range_max,
        # a generic "laserscan" sensor's units ("m") would force metres on preprocessed Hokuyo mm
        units=sensor.units if sensor.model == "hokuyo_utm30lx" else None,
    )


def sensor_static_pose(sensor: Sensor) -> Transform | None:
    """The laser's pose on its platform (base_frame -> laser) from the log, or None when unknown.

    Bags: the chain of static transforms (/tf_static, constant /tf) from base_frame to the
    scan's frame_id. CARMEN: the laser pose relative to the robot pose of the first record.
    """
    if sensor.path is None or not sensor.path.exists():
        return None
    if sensor.kind == "rosbag" and sensor.topic:
        try:
            return rosbag.laser_static_pose(sensor.path, sensor.topic, sensor.base_frame)
        except (rosbag.BagError, FileNotFoundError):
            return None
    if sensor.fmt == "carmen":
        return carmen.carmen_static_pose(sensor.path, sensor.base_frame)
    return None
