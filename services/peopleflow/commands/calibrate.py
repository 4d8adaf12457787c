"""`peopleflow calibrate SITE --out calibration.json [--plot FILE.png]`

Reads every sensor's recorded source (file: or rosbag:), fits a background model per
sensor, aligns every non-reference sensor to the reference in space (ICP) and time
(coarse-to-fine correlation of the moving foreground), writes calibration.json (the
contract's format plus fit figures) and the background models beside it
(`<out stem>.background/<sensor>.npz`), and prints a short fit report.

`--plot` draws both sensors' backgrounds in the site frame before (site-file poses, or
all at the origin) and after alignment, like the crossroads paper's Fig. 5.

Site parameters: an optional [calibration] table (besides `file`) sets
CalibrationParams fields, e.g. `motion = "moving"`, `max_offset_s = 120`, `iterations = 4`.
Exit status 0; 2 for a bad site file, a missing log or a log without scans; 1 when the
alignment itself fails or a clock offset could not be found (the file is still written,
that sensor with time_offset_ms 0 and "time_offset_found": false).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from .. import preflight
from ..algorithms.params import from_dict
from ..calibration import CalibrationParams, CalibrationResult, SensorRecording, calibrate
from ..config import SiteError, load_site
from ..errors import check_writable_file
from ..io.calibration_file import (
    background_dir,
    file_provenance,
    save_background,
    write_calibration,
)
from ..io.records import ReadStats


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("site", help="site file (TOML)")
    p.add_argument("--out", help="calibration file to write (default: the site's [calibration] file, "
                                 "else calibration.json beside the site file)")
    p.add_argument("--plot", help="PNG: backgrounds in the site frame before / after alignment")
    p.add_argument("--motion", choices=("auto", "fixed", "moving"), help="fixed sensors or sensors moving together "
                                                                         "(default: from the site, else auto)")
    p.add_argument("--max-offset", type=float, metavar="S", help="largest clock offset to search, seconds")
    p.add_argument("--ignore-poses", action="store_true", help="do not use the site file's poses as initial guesses")
    p.add_argument("--seed", type=int, help="seed of the evolutionary search (default 0)")
    p.add_argument("--no-backgrounds", action="store_true", help="do not save the background models")
    p.add_argument("--max-scans", type=int, default=30000, metavar="N",
                   help="per sensor: thin longer logs evenly to at most N scans (memory; default 30000)")


def _params(site_params: dict, args: argparse.Namespace) -> CalibrationParams:
    # unknown keys and types were checked when the site was loaded (config.SCHEMA)
    try:
        params = from_dict(CalibrationParams, site_params)
    except (TypeError, ValueError) as e:
        raise SiteError(f"[calibration]: {e}") from None
    if params.motion not in ("auto", "fixed", "moving"):
        raise SiteError(f"[calibration] motion {params.motion!r}: expected auto, fixed or moving")
    if args.motion:
        params.motion = args.motion
    if args.max_offset is not None:
        params.max_offset_s = args.max_offset
    if args.seed is not None:
        params.seed = args.seed
    return params


def load_recordings(site, use_poses: bool = True, max_scans: int | None = None,
                    ) -> tuple[list[SensorRecording], dict[str, ReadStats]]:
    """Every sensor's scans as arrays; SiteError (one line) when a source cannot be used."""
    from ..io.sources import SourceError, read_sensor

    recs: list[SensorRecording] = []
    stats: dict[str, ReadStats] = {}
    for i, s in enumerate(site.sensors):
        if not s.recorded:
            raise SiteError(f"sensor {s.id!r}: calibrate needs a recorded source (file: or rosbag:), not {s.source!r}")
        st = ReadStats()
        try:
            scans = read_sensor(s, report=lambda line: print(line, file=sys.stderr), stats=st)
            pose = (s.pose.x, s.pose.y, s.pose.yaw) if s.pose is not None and (use_poses or i == 0) else None
            rec = SensorRecording.from_scans(s.id, scans, pose_guess=pose, source=s.source,
                                             range_max=s.range_max if s.range_max > 0 else None,
                                             max_scans=max_scans)
        except SourceError as e:
            raise SiteError(str(e)) from None
        except ValueError as e:
            raise SiteError(f"{s.source}: {e}") from None
        recs.append(rec)
        stats[s.id] = st
    return recs, stats


def report_lines(result: CalibrationResult, elapsed_s: float) -> list[str]:
    lines = [f"calibrated {len(result.sensors)} sensors ({result.motion}) in {elapsed_s:.1f} s; "
             f"reference {result.reference}"]
    for sid, f in result.sensors.items():
        if sid == result.reference:
            lines.append(f"  {sid}: reference  x={f.x:.3f} y={f.y:.3f} yaw={math.degrees(f.yaw):.2f} deg")
            continue
        lines.append(
            f"  {sid}: x={f.x:.3f} m y={f.y:.3f} m yaw={math.degrees(f.yaw):.2f} deg "
            f"time_offset={f.time_offset_ms:.1f} ms | ICP rmse {f.icp_rmse_m * 100:.1f} cm, "
            f"overlap {f.overlap:.0%}, kept {f.keep:.0%} | time corr {f.time_score:.2f}"
            + (f" (peak ratio {f.time_peak_ratio:.1f})" if math.isfinite(f.time_peak_ratio) else ""))
        for w in f.warnings:
            lines.append(f"    warning: {w}")
    return lines


def plot(result: CalibrationResult, recordings: list[SensorRecording], path: str | Path) -> Path:
    """Backgrounds in the site frame before (site-file poses or the origin) and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..algorithms import icp
    from ..algorithms.background import fit

    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    colours = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for ax, title, after in ((axes[0], "before alignment", False), (axes[1], "after alignment", True)):
        for k, rec in enumerate(recordings):
            model = result.backgrounds.get(rec.id) or fit(rec.ranges, rec.angle_min, rec.angle_increment)
            if result.motion == "moving":
                # no stationary background on a moving platform: one set of simultaneous
                # scans (the reference's middle scan and each other's nearest on its clock)
                import numpy as np
                t_mid = recordings[0].stamps_ns[len(recordings[0].stamps_ns) // 2]
                off_ns = result.sensors[rec.id].time_offset_ms * 1e6 if after else 0.0
                i = int(np.argmin(np.abs(rec.stamps_ns + off_ns - t_mid)))
                r = rec.ranges[i]
                ok = np.isfinite(r)
                pts = np.column_stack([r[ok] * np.cos(rec.angles[ok]), r[ok] * np.sin(rec.angles[ok])])
            else:
                pts = model.points()
            if after:
                f = result.sensors[rec.id]
                pose = (f.x, f.y, f.yaw)
            else:
                pose = rec.pose_guess or (0.0, 0.0, 0.0)
            xy = icp.transform(pts, pose)
            c = colours[k % len(colours)]
            ax.plot(xy[:, 0], xy[:, 1], ".", ms=1.5, color=c, label=rec.id)
            ax.plot([pose[0]], [pose[1]], marker=(3, 0, math.degrees(pose[2]) - 90), ms=12, color=c)
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="upper right", markerscale=8)
    fig.suptitle("background models in the site frame" if result.motion == "fixed"
                 else "simultaneous scans in the reference sensor's frame (moving platform)")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _relative(path: Path, folder: Path) -> str:
    try:
        return str(path.resolve().relative_to(folder))
    except ValueError:
        return str(path.resolve())


def main(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    try:
        params = _params(site.params("calibration"), args)
    except SiteError as e:
        raise SiteError(f"{site.path}: {e}") from None
    out = Path(args.out) if args.out else (site.calibration_file or site.folder / "calibration.json")
    # Everything that could stop us after minutes of work is checked first.
    check_writable_file(out)
    if args.plot:
        check_writable_file(Path(args.plot), what="--plot")
    preflight.check_sources(site)
    t0 = time.monotonic()
    recordings, stats = load_recordings(site, use_poses=not args.ignore_poses, max_scans=args.max_scans)
    if len(recordings) < 2:
        print(f"peopleflow calibrate: {site.path}: one sensor only; nothing to align", file=sys.stderr)
    try:
        result = calibrate(recordings, params)
    except ValueError as e:
        print(f"peopleflow calibrate: {e}", file=sys.stderr)
        return 1
    elapsed = time.monotonic() - t0
    doc = result.to_json()
    write_calibration(out, doc)
    if not args.no_backgrounds and result.motion == "fixed":
        folder = background_dir(out)
        for rec, sensor in zip(recordings, site.sensors, strict=True):
            st = stats[rec.id]
            prov = {"sensor": rec.id, "source": sensor.source, "file": file_provenance(sensor.path),
                    "scans": int(len(rec.stamps_ns)), "first_stamp_ns": int(rec.stamps_ns[0]),
                    "last_stamp_ns": int(rec.stamps_ns[-1]), "bad_lines": st.bad, "site": str(site.path),
                    "created_unix_s": round(time.time(), 3)}
            save_background(folder, rec.id, result.backgrounds[rec.id], prov)
    for line in report_lines(result, elapsed):
        print(line)
    print(f"wrote {out}")
    if site.calibration_file is None or out.resolve() != site.calibration_file.resolve():
        print(f"peopleflow calibrate: note: {site.path} reads its calibration from "
              f"{site.calibration_file or 'nowhere (no [calibration] file)'}, not {out}; "
              f"set [calibration] file = \"{_relative(out, site.folder)}\" to use it", file=sys.stderr)
    if args.plot:
        print(f"wrote {plot(result, recordings, args.plot)}")
    lost = [sid for sid, f in result.sensors.items() if not f.time_found]
    if lost:
        print(f"peopleflow calibrate: no clock offset found for {', '.join(lost)} (see the warnings)", file=sys.stderr)
        return 1
    return 0
