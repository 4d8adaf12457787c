"""Write a simulation to files in the contract's formats, streaming scan by scan.

- `write_simulation(result, out_dir, ts_form="epoch", log_form="raw", include_poses=False) -> Path`
  writes an in-memory `SimResult`;
- `write_scenario(scenario, duration_s, out_dir, seed=0, ts_form=None, log_form=None,
  include_poses=False, progress=None) -> Path` simulates and writes at once, streaming (constant
  memory, for long runs); `ts_form`/`log_form` default to the scenario's.

Both return the site file's path. Layout of `out_dir`:

    site.toml                 [site], [[sensor]] (source = "file:logs/<id>.<csv|txt>"; the
                              reference's pose; other poses only with include_poses),
                              [[portal]]s, [calibration] file = "calibration.json"
    logs/<id>.csv             SICK LMS1xx CSV: raw `TS;H2..H22;R1..R1081` (mm, 0 = no return)
                              or preprocessed `TS;R1..R1081`
    logs/<id>.txt             Hokuyo text: raw `time TS R1..R721` (metres) or preprocessed
                              `TS R1..R721` (mm)
    truth/tracks.csv          t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state,beams
                              (tracks.csv's columns plus `beams`: returns on the person's
                              legs in the latest scan of every sensor, 0 = not seen)
    truth/events.csv          t_ms,track_id,event,x_m,y_m,angle_rad,portal
    truth/calibration.json    true poses and clock offsets, calibration.json format
                              (plus drift_ppm and rate_hz per sensor)
    truth/legs.csv            t_ms,track_id,leg,x_m,y_m (leg 0 = left, 1 = right)
    truth/map.json            the static map: segments, circles, radii
    truth/scenario.json       what produced the files: scenario parameters, sensor models
                              and imperfections, portals, duration, seed

`TS` is epoch milliseconds (`ts_form="epoch"`) or an ISO-8601 UTC date-time with
milliseconds (`"iso"`; a space instead of the `T` in the SICK CSV, as its tool writes). Truth
`t_ms` is always epoch milliseconds on the reference clock; track rows carry the reference
scan's own stamp, event rows the true time.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

import numpy as np

from .scenario import PortalSpec, Scenario
from .simulate import (
    EventRow,
    Frame,
    SensorInfo,
    SimResult,
    iter_simulation,
    sensor_infos,
    truth_rows,
)
from .world import World

TS_FORMS = ("epoch", "iso")
LOG_FORMS = ("raw", "preprocessed")

_TABLES: dict[tuple[str, str], np.ndarray] = {}


def _table(kind: str, sep: str) -> np.ndarray:
    """(65536, 8) uint8: the text of every value 0..65535 mm followed by `sep`, zero-padded.

    Formatting ~1000 numbers per line is the writer's hot spot; looking the bytes up and
    squeezing out the padding in numpy is ~10x faster than str.join."""
    key = (kind, sep)
    if key not in _TABLES:
        texts = [(str(i) if kind == "mm" else (f"{i / 1000:.3f}" if i else "0")) + sep for i in range(65536)]
        _TABLES[key] = np.array(texts, dtype="S8").view(np.uint8).reshape(-1, 8)  # NUL-padded
    return _TABLES[key]


def _join(mm: np.ndarray, kind: str, sep: str) -> str:
    """The values joined by `sep` (no trailing separator)."""
    raw = _table(kind, sep)[mm].ravel()
    return raw[raw != 0].tobytes()[:-1].decode("ascii")


def format_ts(stamp_ns: int, ts_form: str, sep: str = "T") -> str:
    ms = stamp_ns // 1_000_000
    if ts_form == "epoch":
        return str(ms)
    dt = datetime.fromtimestamp(ms // 1000, tz=UTC)
    return dt.strftime(f"%Y-%m-%d{sep}%H:%M:%S") + f".{ms % 1000:03d}"


def _mm(ranges: np.ndarray) -> np.ndarray:
    r = np.rint(ranges.astype(np.float64) * 1000.0)
    r[~np.isfinite(r)] = 0.0
    return np.clip(r, 0, 65535).astype(np.int64)


class _SensorLog:
    def __init__(self, info: SensorInfo, folder: Path, ts_form: str, log_form: str) -> None:
        self.info = info
        self.ts_form = ts_form
        self.log_form = log_form
        self.sick = info.model == "sick_lms1xx"
        self.name = f"{info.id}.csv" if self.sick else f"{info.id}.txt"
        self.fh: TextIO = open(folder / self.name, "w", encoding="ascii", newline="\n")
        self.count = 0
        self.t0_ns: int | None = None

    def write(self, scan) -> None:
        mm = _mm(scan.ranges)
        self.count += 1
        if self.t0_ns is None:
            self.t0_ns = scan.stamp_ns
        if self.sick:
            ts = format_ts(scan.stamp_ns, self.ts_form, sep=" ")
            if self.log_form == "raw":
                head = self._sick_header(scan.stamp_ns)
                line = ts + ";" + head + ";" + _join(mm, "mm", ";")
            else:
                line = ts + ";" + _join(mm, "mm", ";")
        else:
            ts = format_ts(scan.stamp_ns, self.ts_form, sep="T")
            if self.log_form == "raw":
                line = "time " + ts + " " + _join(mm, "m", " ")
            else:
                line = ts + " " + _join(mm, "mm", " ")
        self.fh.write(line + "\n")

    def _sick_header(self, stamp_ns: int) -> str:
        """The 21 fields H2..H22 of an LMS1xx LMDscandata record, filled plausibly."""
        i = self.info
        since_us = (stamp_ns - (self.t0_ns or stamp_ns)) // 1000 + 12_345_678
        fields = [
            1,  # version number
            1,  # device number
            1101234,  # serial number
            0, 0,  # device status
            self.count,  # telegram counter
            self.count,  # scan counter
            since_us,  # time since start-up (us)
            since_us + 1800,  # time of transmission (us)
            0, 0,  # digital inputs / outputs
            int(round(i.rate_hz * 100)),  # scan frequency (1/100 Hz)
            0,  # measurement frequency (none reported)
            0,  # encoders
            1,  # 16-bit channels
            "DIST1",  # channel content
            "3F800000",  # scale factor 1.0 (IEEE float, hex)
            0,  # scale offset
            int(round(math.degrees(i.angle_min) * 10000)) + 900000,  # start angle, SICK's own zero
            int(round(math.degrees(i.angle_increment) * 10000)),  # angular step (1/10000 deg)
            i.beams,  # number of readings
        ]
        return ";".join(str(f) for f in fields)

    def close(self) -> None:
        self.fh.close()


def _toml_str(s: str) -> str:
    return json.dumps(s)


def _site_toml(name: str, sensors: list[SensorInfo], logs: dict[str, str], portals: list[PortalSpec],
               include_poses: bool, comment: str) -> str:
    out = [f"# {comment}", "", "[site]", f"name = {_toml_str(name)}", ""]
    for k, s in enumerate(sensors):
        out += ["[[sensor]]", f"id = {_toml_str(s.id)}", f"model = {_toml_str(s.model)}",
                f"source = {_toml_str('file:logs/' + logs[s.id])}"]
        if k == 0 or include_poses:
            out.append(f"pose = {{ x = {s.x:.6f}, y = {s.y:.6f}, yaw = {s.yaw:.6f} }}")
        else:
            out.append("# pose omitted: found by `peopleflow calibrate` (truth in truth/calibration.json)")
        out.append("")
    for p in portals:
        poly = ", ".join(f"[{x:.3f}, {y:.3f}]" for x, y in p.polygon)
        out += ["[[portal]]", f"name = {_toml_str(p.name)}", f"polygon = [{poly}]", ""]
    out += ["[calibration]", 'file = "calibration.json"', ""]
    return "\n".join(out)


def _calibration(sensors: list[SensorInfo]) -> dict:
    return {"reference": sensors[0].id,
            "sensors": {s.id: {"x": s.x, "y": s.y, "yaw": s.yaw, "time_offset_ms": s.time_offset_ms,
                               "drift_ppm": s.drift_ppm, "rate_hz": s.rate_hz} for s in sensors}}


def _map_json(world: World) -> dict:
    return {"segments": np.round(world.segments, 6).tolist(), "circles": np.round(world.circles, 6).tolist(),
            "radii": world.radii.tolist()}


def _meta(sc: Scenario, duration_s: float, seed: int, ts_form: str, log_form: str) -> dict:
    """What produced these files, to reproduce or describe them."""
    return {
        "scenario": sc.name, "duration_s": duration_s, "seed": seed, "ts_form": ts_form, "log_form": log_form,
        "start_epoch_ms": sc.start_epoch_ms, "arrivals_per_min": sc.arrivals_per_min, "group_prob": sc.group_prob,
        "stop_prob": sc.stop_prob, "stop_s": list(sc.stop_s), "walk_speed": list(sc.walk_speed),
        "via_prob": sc.via_prob, "warmup_s": sc.warmup_s,
        "sensors": [dataclasses.asdict(s) for s in sc.sensors],
        "portals": [{"name": p.name, "polygon": [list(v) for v in p.polygon], "spawn": list(p.spawn),
                     "mouth": list(p.mouth), "weight": p.weight} for p in sc.portals],
    }


def _f(v: float, nd: int = 4) -> str:
    return f"{v:.{nd}f}"


def _t(t_ms: float) -> str:
    return str(int(t_ms)) if float(t_ms).is_integer() else f"{t_ms:.3f}"


def _write_all(out_dir: Path, name: str, sensors: list[SensorInfo], portals: list[PortalSpec], world: World,
               frames: Iterable[tuple[str, object, list, list, list[EventRow]]], ts_form: str, log_form: str,
               include_poses: bool, comment: str, meta: dict | None = None) -> Path:
    if ts_form not in TS_FORMS:
        raise ValueError(f"ts_form {ts_form!r}: expected one of {', '.join(TS_FORMS)}")
    if log_form not in LOG_FORMS:
        raise ValueError(f"log_form {log_form!r}: expected one of {', '.join(LOG_FORMS)}")
    out_dir = Path(out_dir)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    (out_dir / "truth").mkdir(parents=True, exist_ok=True)
    logs = {s.id: _SensorLog(s, out_dir / "logs", ts_form, log_form) for s in sensors}
    events: list[EventRow] = []
    with open(out_dir / "truth" / "tracks.csv", "w", encoding="ascii", newline="\n") as ft, \
         open(out_dir / "truth" / "legs.csv", "w", encoding="ascii", newline="\n") as fl:
        ft.write("t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state,beams\n")
        fl.write("t_ms,track_id,leg,x_m,y_m\n")
        try:
            for sid, scan, rows, legs, evs in frames:
                logs[sid].write(scan)
                events.extend(evs)
                if rows:
                    t = _t(rows[0].t_ms)
                    ft.write("".join(f"{t},{r.track_id},{r.x:.4f},{r.y:.4f},{r.vx:.4f},{r.vy:.4f},"
                                     f"{r.heading:.4f},{r.state},{r.beams}\n" for r in rows))
                    fl.write("".join(f"{t},{p},{leg},{x:.4f},{y:.4f}\n" for _, p, leg, x, y in legs))
        finally:
            for lg in logs.values():
                lg.close()
    with open(out_dir / "truth" / "events.csv", "w", encoding="ascii", newline="\n") as fe:
        fe.write("t_ms,track_id,event,x_m,y_m,angle_rad,portal\n")
        for e in events:
            fe.write(f"{_t(e.t_ms)},{e.track_id},{e.event},{_f(e.x)},{_f(e.y)},{_f(e.angle)},{e.portal}\n")
    (out_dir / "truth" / "calibration.json").write_text(json.dumps(_calibration(sensors), indent=2) + "\n")
    (out_dir / "truth" / "map.json").write_text(json.dumps(_map_json(world)) + "\n")
    if meta is not None:
        (out_dir / "truth" / "scenario.json").write_text(json.dumps(meta, indent=2) + "\n")
    site = out_dir / "site.toml"
    site.write_text(_site_toml(name, sensors, {s.id: logs[s.id].name for s in sensors}, portals,
                               include_poses, comment), encoding="utf-8")
    return site


def write_simulation(result: SimResult, out_dir: Path, ts_form: str = "epoch", log_form: str = "raw",
                     include_poses: bool = False) -> Path:
    """Write an in-memory simulation (see the module docstring); returns the site file path."""
    ref = result.sensors[0].id
    rows_by_t: dict[float, list] = {}
    for r in result.truth_tracks:
        rows_by_t.setdefault(r.t_ms, []).append(r)
    legs_by_t: dict[float, list] = {}
    for lg in result.truth_legs:
        legs_by_t.setdefault(lg[0], []).append(lg)

    def frames():
        first = True
        for sid, lst in result.scans.items():
            for s in lst:
                t = s.stamp_ns // 1_000_000 if s.stamp_ns % 1_000_000 == 0 else s.stamp_ns / 1e6
                rows = rows_by_t.get(t, []) if sid == ref else []
                legs = legs_by_t.get(t, []) if sid == ref else []
                yield sid, s, rows, legs, (result.truth_events if first else [])
                first = False

    comment = (f"simulated by peopleflow: scenario {result.scenario.name!r}, {result.duration_s:g} s, "
               f"seed {result.seed}")
    return _write_all(Path(out_dir), result.scenario.name, result.sensors, result.portals, result.world,
                      frames(), ts_form, log_form, include_poses, comment,
                      _meta(result.scenario, result.duration_s, result.seed, ts_form, log_form))


def write_scenario(scenario: Scenario, duration_s: float, out_dir: Path, seed: int = 0,
                   ts_form: str | None = None, log_form: str | None = None, include_poses: bool = False,
                   progress: Callable[[float], None] | None = None) -> Path:
    """Simulate and write at once, streaming (constant memory); returns the site file path.
    `progress(t_s)` is called about once per simulated second."""
    sensors = sensor_infos(scenario)

    def frames():
        last = -1
        fr: Frame
        for fr in iter_simulation(scenario, duration_s, seed):
            rows, legs = truth_rows(fr)
            if progress is not None:
                sec = int(fr.t_ns // 1_000_000_000)
                if sec != last:
                    last = sec
                    progress((fr.t_ns / 1e9) - scenario.start_epoch_ms / 1000.0)
            yield fr.sensor, fr.scan, rows, legs, fr.events

    comment = f"simulated by peopleflow: scenario {scenario.name!r}, {duration_s:g} s, seed {seed}"
    return _write_all(Path(out_dir), scenario.name, sensors, list(scenario.portals), scenario.world, frames(),
                      ts_form or scenario.ts_form, log_form or scenario.log_form, include_poses, comment,
                      _meta(scenario, duration_s, seed, ts_form or scenario.ts_form, log_form or scenario.log_form))
