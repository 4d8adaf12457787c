"""A simulated site from a site TOML: `scenario_from_site(path, crowd=None) -> Scenario`.

The site file is the contract's (section 2) with every sensor `source = "sim"` and a pose,
plus a `[sim]` table for the world and the crowd; everything in it is optional:

    [[sensor]]
    id = "front"
    model = "hokuyo_utm30lx"
    source = "sim"
    pose = { x = 8.0, y = 0.0, yaw = 3.14159 }
    time_offset_ms = 1234.0        # sim only: t_ref = t_sensor + time_offset_ms (not on the first)
    drift_ppm = 0.0                # sim only

    [[portal]]                     # spawn and mouth default to the polygon's centroid and
    name = "west"                  # the nearest walkable point to it
    polygon = [[-1, -1], [0.5, -1], [0.5, 1], [-1, 1]]
    spawn = [-0.5, 0.0]
    mouth = [1.0, 0.0]

    [sim]
    walls = [[x1, y1, x2, y2], ...]          # segments
    polylines = [[[x, y], [x, y], ...], ...] # open polylines
    boxes = [[x0, y0, x1, y1], ...]          # closed rectangles (obstacles)
    pillars = [[x, y, r], ...]
    walkable = [[x0, y0, x1, y1], ...]       # open floor for via points and stops
    arrivals_per_min = 6.0
    group_prob = 0.3
    stop_prob = 0.2
    stop_s = [5.0, 60.0]
    stop_spots = [[x, y], ...]
    walk_speed = [1.0, 1.5]
    start_epoch_ms = 1375192800000
    ts_form = "epoch"              # or "iso"
    log_form = "raw"               # or "preprocessed"

Errors are `SiteError`s naming the file, like `load_site`'s.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ..config import SiteError, load_site
from .geometry import box_segments, polygon_segments
from .lidar import MODELS, SensorSpec
from .scenario import PortalSpec, Scenario
from .world import World


def _pairs(v: Any, n: int, what: str, fail) -> list[list[float]]:
    try:
        out = [[float(a) for a in item] for item in (v or [])]
    except (TypeError, ValueError):
        raise fail(f"[sim] {what}: expected a list of {n}-number lists") from None
    if any(len(item) != n for item in out):
        raise fail(f"[sim] {what}: expected a list of {n}-number lists")
    return out


def scenario_from_site(path: Path, crowd: float | None = None) -> Scenario:
    """Build a `Scenario` from a site TOML with sim sensors (see the module docstring)."""
    path = Path(path)
    site = load_site(path, check_files=False)
    raw = tomllib.loads(path.read_text(encoding="utf-8"))

    def fail(msg: str) -> SiteError:
        return SiteError(f"{path}: {msg}")

    sim = raw.get("sim", {}) or {}
    if not isinstance(sim, dict):
        raise fail("[sim] must be a table")
    segs: list[list[float]] = _pairs(sim.get("walls"), 4, "walls", fail)
    for k, pl in enumerate(sim.get("polylines", []) or []):
        pts = _pairs(pl, 2, f"polylines #{k + 1}", fail)
        if len(pts) >= 2:
            segs += polygon_segments(pts, closed=False).tolist()
    for b in _pairs(sim.get("boxes"), 4, "boxes", fail):
        segs += box_segments(*b).tolist()
    pillars = _pairs(sim.get("pillars"), 3, "pillars", fail)
    walkable = [tuple(w) for w in _pairs(sim.get("walkable"), 4, "walkable", fail)]
    world = World(segments=np.array(segs).reshape(-1, 4), circles=[p[:2] for p in pillars],
                  radii=[p[2] for p in pillars], walkable=walkable)

    sensors = []
    for k, (s, s_raw) in enumerate(zip(site.sensors, raw.get("sensor", []), strict=True)):
        if s.kind != "sim":
            raise fail(f"sensor {s.id!r}: source must be \"sim\" to simulate (got {s.source!r})")
        if s.model not in MODELS:
            raise fail(f"sensor {s.id!r}: model {s.model!r} cannot be simulated (expected one of {', '.join(MODELS)})")
        if s.pose is None:
            raise fail(f"sensor {s.id!r}: a simulated sensor needs a pose")
        offset = float(s_raw.get("time_offset_ms", 0.0))
        if k == 0 and offset != 0.0:
            raise fail(f"sensor {s.id!r}: the reference sensor's time_offset_ms must be 0")
        sensors.append(SensorSpec(s.id, s.model, s.pose.x, s.pose.y, s.pose.yaw, time_offset_ms=offset,
                                  drift_ppm=float(s_raw.get("drift_ppm", 0.0)),
                                  beams=s.beams, angle_min_deg=float(np.degrees(s.angle_min)),
                                  angle_increment_deg=float(np.degrees(s.angle_increment)),
                                  range_max=s.range_max))

    portals = []
    for p, p_raw in zip(site.portals, raw.get("portal", []), strict=True):
        poly = np.asarray(p.polygon)
        centre = (float(poly[:, 0].mean()), float(poly[:, 1].mean()))
        spawn = tuple(float(a) for a in p_raw.get("spawn", centre))
        if "mouth" in p_raw:
            mouth = tuple(float(a) for a in p_raw["mouth"])
        elif walkable:
            cands = [(min(max(centre[0], x0), x1), min(max(centre[1], y0), y1)) for x0, y0, x1, y1 in walkable]
            mouth = min(cands, key=lambda c: (c[0] - centre[0]) ** 2 + (c[1] - centre[1]) ** 2)
        else:
            mouth = centre
        portals.append(PortalSpec(p.name, list(p.polygon), spawn, mouth, float(p_raw.get("weight", 1.0))))

    params: dict[str, Any] = {}
    try:
        for key in ("arrivals_per_min", "group_prob", "stop_prob", "via_prob", "warmup_s"):
            if key in sim:
                params[key] = float(sim[key])
        for key in ("stop_s", "walk_speed"):
            if key in sim:
                a, b = (float(x) for x in sim[key])
                params[key] = (a, b)
        if "stop_spots" in sim:
            params["stop_spots"] = [tuple(v) for v in _pairs(sim["stop_spots"], 2, "stop_spots", fail)]
        if "start_epoch_ms" in sim:
            params["start_epoch_ms"] = int(sim["start_epoch_ms"])
    except (TypeError, ValueError):
        raise fail("[sim]: bad number") from None
    for key, allowed in (("ts_form", ("epoch", "iso")), ("log_form", ("raw", "preprocessed"))):
        if key in sim:
            if sim[key] not in allowed:
                raise fail(f"[sim] {key} {sim[key]!r}: expected one of {', '.join(allowed)}")
            params[key] = sim[key]
    sc = Scenario(name=site.name, world=world, sensors=sensors, portals=portals, **params)
    if crowd is not None:
        sc.arrivals_per_min *= float(crowd)
    return sc
