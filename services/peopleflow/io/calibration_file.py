"""calibration.json and the background model artefacts that go with it.

calibration.json (the contract, section 4):

    {"reference": "sick",
     "sensors": {"sick": {"x": 0.0, "y": 0.0, "yaw": 0.0, "time_offset_ms": 0.0},
                 "hokuyo": {"x": ..., "y": ..., "yaw": ..., "time_offset_ms": 25364.0,
                            "icp_rmse_m": 0.021, ...}}}

t_ref = t_sensor + time_offset_ms; x, y, yaw are the sensor's pose in the site frame.
Extra keys (fit figures, warnings) are allowed and kept.

Background models are saved beside it, one file per sensor:
`<out stem>.background/<sensor>.npz` holding mean, std, count (per beam), angle_min,
angle_increment and a JSON `provenance` (the log it was learnt from: path, size, mtime,
sha256, scan count, first and last stamp).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..algorithms.background import BackgroundModel
from ..config import SiteError
from ..messages import MessageError


class CalibrationFileError(SiteError):
    """A calibration file that cannot be used; str() is one line naming the file."""


REQUIRED = ("x", "y", "yaw", "time_offset_ms")


@dataclass
class SensorCalibration:
    x: float
    y: float
    yaw: float
    time_offset_ms: float
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"x": self.x, "y": self.y, "yaw": self.yaw, "time_offset_ms": self.time_offset_ms, **self.extra}


@dataclass
class Calibration:
    reference: str
    sensors: dict[str, SensorCalibration]
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"reference": self.reference, "sensors": {k: v.as_dict() for k, v in self.sensors.items()},
                **self.extra}


def parse_calibration(doc: Any, where: str = "<calibration>") -> Calibration:
    """Check a decoded calibration.json; raises CalibrationFileError (one line)."""
    def fail(msg: str) -> CalibrationFileError:
        return CalibrationFileError(f"{where}: {msg}")

    if not isinstance(doc, dict):
        raise fail("not a JSON object")
    ref = doc.get("reference")
    if not isinstance(ref, str) or not ref:
        raise fail("missing \"reference\" (the reference sensor's id)")
    sensors = doc.get("sensors")
    if not isinstance(sensors, dict) or not sensors:
        raise fail("missing \"sensors\" object")
    if ref not in sensors:
        raise fail(f"reference sensor {ref!r} is not in \"sensors\"")
    try:
        out = {sid: _parse_sensor(sid, s) for sid, s in sensors.items()}
    except ValueError as e:
        raise fail(str(e)) from None
    return Calibration(ref, out, {k: v for k, v in doc.items() if k not in ("reference", "sensors")})


def _parse_sensor(sid: Any, s: Any) -> SensorCalibration:
    """One sensor's entry of a calibration file or message; ValueError says what is wrong."""
    if not isinstance(sid, str):
        raise ValueError(f"sensor id {sid!r} is not a string")
    if not isinstance(s, dict):
        raise ValueError(f"sensor {sid!r}: not an object")
    vals = []
    for k in REQUIRED:
        v = s.get(k)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise ValueError(f"sensor {sid!r}: {k} must be a finite number, got {v!r}")
        vals.append(float(v))
    return SensorCalibration(*vals, extra={k: v for k, v in s.items() if k not in REQUIRED})


def sensors_of_message(msg: Any) -> dict[str, SensorCalibration]:
    """Each sensor's pose and clock offset from a `calibration` bus message (time-sync's),
    checked as the file's are. Raises MessageError, one line, for a message that does not
    fit: its consumer reports it and keeps what it has (time-sync repeats its message every
    second, so an exception there would crash-loop the consumer)."""
    if not isinstance(msg, dict) or msg.get("kind") != "calibration":
        raise MessageError(f"not a calibration message: {type(msg).__name__} of kind {_kind(msg)!r}")
    sensors = msg.get("sensors")
    if not isinstance(sensors, dict):
        raise MessageError(f"calibration message: \"sensors\" must map sensor ids to poses, got {sensors!r:.60}")
    try:
        return {sid: _parse_sensor(sid, s) for sid, s in sensors.items()}
    except ValueError as e:
        raise MessageError(f"calibration message: {e}") from None


def _kind(msg: Any) -> Any:
    return msg.get("kind") if isinstance(msg, dict) else None


def read_calibration(path: str | Path) -> Calibration:
    p = Path(path)
    if not p.exists():
        raise CalibrationFileError(f"{p}: calibration file not found")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise CalibrationFileError(f"{p}:{e.lineno}: invalid JSON: {e.msg}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"{p}: unreadable calibration file: {e}") from None
    return parse_calibration(doc, str(p))


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_calibration(path: str | Path, calibration: Calibration | dict[str, Any]) -> Path:
    """Write calibration.json (validated first; written atomically)."""
    p = Path(path)
    doc = calibration.as_dict() if isinstance(calibration, Calibration) else calibration
    parse_calibration(doc, str(p))  # never write a file that would not read back
    _atomic_write(p, json.dumps(doc, indent=2) + "\n")
    return p


# ---------------------------------------------------------------------------- backgrounds

def background_dir(calibration_path: str | Path) -> Path:
    """`<out stem>.background/` beside the calibration file."""
    p = Path(calibration_path)
    return p.with_name(p.stem + ".background")


def file_provenance(path: str | Path | None, hash_bytes: int | None = None) -> dict[str, Any]:
    """Where data came from: path, size, mtime and sha256 of the file (of its first
    hash_bytes when given, for huge logs)."""
    if path is None:
        return {}
    p = Path(path)
    out: dict[str, Any] = {"path": str(p)}
    try:
        st = p.stat()
    except OSError:
        return out
    out.update(size=st.st_size, mtime_ns=st.st_mtime_ns)
    h = hashlib.sha256()
    left = hash_bytes if hash_bytes is not None else st.st_size
    try:
        with open(p, "rb") as f:
            while left > 0:
                chunk = f.read(min(1 << 20, left))
                if not chunk:
                    break
                h.update(chunk)
                left -= len(chunk)
        out["sha256"] = h.hexdigest()
        if hash_bytes is not None and hash_bytes < st.st_size:
            out["sha256_of_first_bytes"] = hash_bytes
    except OSError:
        pass
    return out


def save_background(folder: str | Path, sensor_id: str, model: BackgroundModel,
                    provenance: dict[str, Any] | None = None) -> Path:
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{sensor_id}.npz"
    tmp = d / f".{sensor_id}.tmp.npz"
    np.savez_compressed(
        tmp, mean=model.mean.astype(np.float32), std=model.std.astype(np.float32),
        count=model.count.astype(np.int32), angle_min=np.float64(model.angle_min),
        angle_increment=np.float64(model.angle_increment), std_floor=np.float64(model.std_floor),
        scans=np.int64(model.scans), sensor=np.str_(sensor_id),
        provenance=np.str_(json.dumps(provenance or {}, sort_keys=True)),
    )
    os.replace(tmp, path)
    return path


def load_background(path: str | Path) -> tuple[BackgroundModel, dict[str, Any]]:
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            model = BackgroundModel(
                mean=z["mean"].astype(np.float32), std=z["std"].astype(np.float32),
                count=z["count"].astype(np.int32), angle_min=float(z["angle_min"]),
                angle_increment=float(z["angle_increment"]), std_floor=float(z["std_floor"]),
                scans=int(z["scans"]))
            prov = json.loads(str(z["provenance"]))
    except (OSError, KeyError, ValueError) as e:
        raise CalibrationFileError(f"{p}: not a background model file: {e}") from None
    return model, prov


def load_backgrounds(calibration_path: str | Path, sensor_ids: Iterable[str],
                     report: Callable[[str], None]) -> dict[str, BackgroundModel]:
    """The background models saved beside a calibration file, for the sensors that have one;
    a damaged model file is reported (one line naming it) and left out."""
    folder = background_dir(calibration_path)
    models: dict[str, BackgroundModel] = {}
    for sid in sensor_ids:
        f = folder / f"{sid}.npz"
        if f.exists():
            try:
                models[sid], _ = load_background(f)
            except CalibrationFileError as e:
                report(str(e))
    return models


def site_calibration(site: Any, report: Callable[[str], None]) -> tuple[dict[str, Any], dict[str, BackgroundModel]]:
    """What the fusion stage starts from: each sensor's calibration (pose, clock offset) from
    the site's calibration file and the background models saved beside it. Without a file,
    nothing (the site file's poses, offsets 0); a damaged file is reported, not fatal."""
    from ..algorithms.pipeline import SensorCal

    path = site.calibration_file
    if path is None or not Path(path).exists():
        return {}, {}
    cal: dict[str, Any] = {}
    try:
        for sid, s in read_calibration(path).sensors.items():
            cal[sid] = SensorCal(s.x, s.y, s.yaw, s.time_offset_ms)
    except CalibrationFileError as e:
        report(f"{e}; using the site file's poses")
    backgrounds = load_backgrounds(path, [s.id for s in site.sensors], lambda line: report(
        f"{line}; learning that sensor's background from its first scans"))
    return cal, backgrounds
