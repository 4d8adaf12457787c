"""Checks of a whole site before any process starts (`run`, `calibrate`, `demo`).

Every mistake found here is a `UserError`: one line naming the file and what to do,
exit 2, and nothing has been started or written. What a check cannot see in
advance (a disk that fills up, a device that unplugs) is the running graph's to
handle.
"""

from __future__ import annotations

from pathlib import Path

from .config import Sensor, Site
from .errors import UserError


def check_sources(site: Site) -> None:
    """Every recorded source opens as configured (a bag with its topic) and holds a scan."""
    for sensor in site.sensors:
        if sensor.recorded:
            _check_recorded(site, sensor)


def _check_recorded(site: Site, sensor: Sensor) -> None:
    from .io.records import ReadStats, Scan

    where = f"{site.path}: sensor {sensor.id!r}"
    stats = ReadStats()
    if sensor.kind == "mcap":
        from .io.capture import CaptureError, read_sensor_scans

        try:
            records = read_sensor_scans(sensor.path, sensor.id, report=None)
            first = next((r for r in records if isinstance(r, Scan)), None)
        except (CaptureError, OSError, ValueError) as e:
            raise UserError(f"{where}: {sensor.source}: {e}") from None
        if first is None:
            raise UserError(f"{where}: {sensor.source}: no scans of sensor {sensor.id!r} in this capture "
                            f"(its scans are on a topic ending in /{sensor.id}/scan)")
        return
    from .io.sources import SourceError, read_sensor

    try:
        records = read_sensor(sensor, report=None, stats=stats)
        first = next((r for r in records if isinstance(r, Scan)), None)
    except SourceError as e:
        raise UserError(f"{where}: {e}") from None
    except OSError as e:
        raise UserError(f"{where}: {sensor.source}: unreadable: {e.strerror or e}") from None
    if first is None:
        problem = f"; {stats.problems[0]}" if stats.problems else ""
        seen = f" ({stats.bad} bad line(s){problem})" if stats.bad else ""
        raise UserError(f"{where}: {sensor.source}: no scans in this log{seen}")


def check_poses(site: Site) -> None:
    """Every sensor but the reference has a pose, from the site file or its calibration.

    Without one, fusion would have to put the sensor at the origin: tracks from two
    sensors that disagree by metres, with nothing said but a line at start."""
    missing = [s for s in site.sensors[1:] if s.pose is None]
    if not missing:
        return
    cal_file = site.calibration_file
    known: set[str] = set()
    if cal_file is not None and cal_file.exists():
        from .io.calibration_file import read_calibration

        known = set(read_calibration(cal_file).sensors)  # a bad file is a UserError naming it
    missing = [s for s in missing if s.id not in known]
    if not missing:
        return
    names = ", ".join(repr(s.id) for s in missing)
    if cal_file is None:
        why = "and the site file has no [calibration] file"
    elif not cal_file.exists():
        why = f"and its calibration file {cal_file} does not exist"
    else:
        why = f"and its calibration file {cal_file} does not hold {'it' if len(missing) == 1 else 'them'}"
    hint = f"run `peopleflow calibrate {site.path}`" + ("" if cal_file is not None else " and add [calibration] file = \"calibration.json\"")
    raise UserError(f"{site.path}: sensor {names} has no pose {why}; {hint}, or give it a pose = {{ x = .., y = .., yaw = .. }}")


def check_run(site: Site, out_dir: Path, record_only: bool = False) -> None:
    """Everything `peopleflow run` needs before it starts a process (a capture alone
    needs no poses)."""
    from .errors import check_writable_dir

    check_writable_dir(out_dir)
    check_sources(site)
    if not record_only:
        check_poses(site)
