"""Built-in scenarios: `get(name, **overrides) -> Scenario`.

Names (`NAMES`):

- `hall`: the crossroads hall of the paper, 19 m x 6 m, four hallways (west, east, north,
  south), a staircase, two room doors, two vending machines, wall pilasters, a round pillar
  and a bin; a SICK LMS1xx on the south wall facing north and a Hokuyo UTM-30LX on the north
  wall facing south (their fields of view overlap over the whole hall); portals at the
  hallway mouths, the doors and the stairs. The Hokuyo's clock is 25364 ms behind (like the
  paper's logs): t_ref = t_hokuyo + 25364.
- `corridor`: a 12 m x 3 m corridor, open at both ends, a niche and a box for ICP, the same
  two sensors, fewer people: small and fast for tests.
- `room`: a closed 8 m x 5 m room with one SICK in a corner, turned 45 deg, and nobody in
  it (background only).

The maps are drawn in a convenient drawing frame and moved so that the reference sensor
(the SICK) is at (0, 0, 0) of the site frame, which is then the frame of the site file.

Overrides (keyword arguments of `get`): any `Scenario` field (`arrivals_per_min`,
`group_prob`, `stop_prob`, `stop_s`, `ts_form`, `log_form`, `start_epoch_ms`, ...), plus
`crowd` (a factor on the preset's arrival rate), `time_offsets` ({sensor id: ms}),
`drift_ppm` ({sensor id: ppm}), `poses` ({sensor id: (x, y, yaw)} in the site frame; the
reference stays at the origin unless given) and `sensors` (list of sensor ids to keep, reference first).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .geometry import box_segments, transform_points
from .lidar import SensorSpec
from .scenario import PortalSpec, Scenario
from .world import World

NAMES = ("hall", "corridor", "room")
HOKUYO_OFFSET_MS = 25364.0


def _rect_poly(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _hline(y: float, *spans: tuple[float, float]) -> list[list[float]]:
    return [[a, y, b, y] for a, b in spans]


def _vline(x: float, *spans: tuple[float, float]) -> list[list[float]]:
    return [[x, a, x, b] for a, b in spans]


def _rebase(name: str, world: World, sensors: list[SensorSpec], portals: list[PortalSpec],
            stop_spots: list[tuple[float, float]], **params) -> Scenario:
    """Move everything so the first sensor sits at the origin of the site frame, facing +x."""
    ref = sensors[0]
    yaw = -ref.yaw
    c, s = math.cos(yaw), math.sin(yaw)
    tx = -(c * ref.x - s * ref.y)
    ty = -(s * ref.x + c * ref.y)

    def tp(p):
        q = transform_points([p], tx, ty, yaw)[0]
        return (round(float(q[0]), 6), round(float(q[1]), 6))

    new_sensors = []
    for sp in sensors:
        x, y = tp((sp.x, sp.y))
        new_sensors.append(dataclasses.replace(sp, x=x, y=y, yaw=math.remainder(sp.yaw + yaw, 2 * math.pi)))
    new_portals = [PortalSpec(p.name, [tp(v) for v in p.polygon], tp(p.spawn), tp(p.mouth), p.weight)
                   for p in portals]
    return Scenario(name=name, world=world.transformed(tx, ty, yaw), sensors=new_sensors,
                    portals=new_portals, stop_spots=[tp(v) for v in stop_spots], **params)


def hall() -> Scenario:
    """The crossroads hall (drawing frame: hall floor x 0..19, y 0..6)."""
    segs: list[list[float]] = []
    # Hall outline with openings: south wall (door_a, south hallway, door_b), north wall
    # (vending machines in front, north hallway, stairs), west and east hallway mouths.
    segs += _hline(0.0, (0.0, 3.5), (4.5, 8.5), (10.5, 14.5), (15.5, 19.0))
    segs += _hline(6.0, (0.0, 8.5), (10.5, 13.5), (16.0, 19.0))
    segs += _vline(0.0, (0.0, 1.75), (4.25, 6.0))
    segs += _vline(19.0, (0.0, 1.75), (4.25, 6.0))
    # Hallways, 6 m long, closed at the far end (a door or a window).
    segs += _hline(1.75, (-6.0, 0.0)) + _hline(4.25, (-6.0, 0.0)) + _vline(-6.0, (1.75, 4.25))
    segs += _hline(1.75, (19.0, 25.0)) + _hline(4.25, (19.0, 25.0)) + _vline(25.0, (1.75, 4.25))
    segs += _vline(8.5, (6.0, 12.0)) + _vline(10.5, (6.0, 12.0)) + _hline(12.0, (8.5, 10.5))
    segs += _vline(8.5, (-6.0, 0.0)) + _vline(10.5, (-6.0, 0.0)) + _hline(-6.0, (8.5, 10.5))
    # Rooms behind the two doors.
    segs += _vline(2.0, (-4.0, 0.0)) + _vline(6.0, (-4.0, 0.0)) + _hline(-4.0, (2.0, 6.0))
    segs += _vline(13.0, (-4.0, 0.0)) + _vline(17.0, (-4.0, 0.0)) + _hline(-4.0, (13.0, 17.0))
    # Staircase: side walls; the laser (~0.3 m up) meets the second riser.
    segs += _vline(13.5, (6.0, 9.0)) + _vline(16.0, (6.0, 9.0)) + _hline(6.9, (13.5, 16.0))
    # Two vending machines against the north wall (0.9 m wide, 0.8 m deep).
    segs += box_segments(3.0, 5.2, 3.9, 6.0).tolist() + box_segments(4.1, 5.25, 5.0, 6.0).tolist()
    # Wall pilasters (corners for ICP).
    for x0 in (7.0, 12.0):
        segs += box_segments(x0, 0.0, x0 + 0.4, 0.3).tolist()
        segs += box_segments(x0, 5.7, x0 + 0.4, 6.0).tolist()
    world = World(segments=np.array(segs), circles=[(12.5, 2.4), (18.6, 0.45)], radii=[0.25, 0.2],
                  walkable=[(1.0, 1.0, 18.0, 5.0)], labels=["crossroads hall"],
                  floor=[_rect_poly(*r) for r in ((0.0, 0.0, 19.0, 6.0), (-6.0, 1.75, 0.0, 4.25),
                                                  (19.0, 1.75, 25.0, 4.25), (8.5, 6.0, 10.5, 12.0),
                                                  (8.5, -6.0, 10.5, 0.0), (2.0, -4.0, 6.0, 0.0),
                                                  (13.0, -4.0, 17.0, 0.0), (13.5, 6.0, 16.0, 6.9))])
    portals = [
        PortalSpec("west", _rect_poly(-3.0, 1.75, 0.6, 4.25), (-2.5, 3.0), (0.8, 3.0), 1.0),
        PortalSpec("east", _rect_poly(18.4, 1.75, 22.0, 4.25), (21.5, 3.0), (18.2, 3.0), 1.0),
        PortalSpec("north", _rect_poly(8.5, 5.4, 10.5, 9.0), (9.5, 8.5), (9.5, 5.2), 1.0),
        PortalSpec("south", _rect_poly(8.5, -3.0, 10.5, 0.6), (9.5, -2.5), (9.5, 0.8), 1.0),
        PortalSpec("stairs", _rect_poly(13.5, 5.4, 16.0, 6.9), (14.75, 6.6), (14.75, 5.0), 0.6),
        PortalSpec("door_a", _rect_poly(3.5, -1.0, 4.5, 0.6), (4.0, -0.7), (4.0, 0.9), 0.3),
        PortalSpec("door_b", _rect_poly(14.5, -1.0, 15.5, 0.6), (15.0, -0.7), (15.0, 0.9), 0.3),
    ]
    # The Hokuyo's host stamps less steadily (USB), and both hosts miss a scan now and then.
    sensors = [
        SensorSpec("sick", "sick_lms1xx", 1.5, 0.2, math.pi / 2, scan_drop=0.0005),
        SensorSpec("hokuyo", "hokuyo_utm30lx", 17.5, 5.8, -math.pi / 2, time_offset_ms=HOKUYO_OFFSET_MS,
                   jitter_ms=1.0, scan_drop=0.0005),
    ]
    stop_spots = [(3.45, 4.5), (4.55, 4.5), (9.5, 3.0), (6.0, 2.0)]
    return _rebase("hall", world, sensors, portals, stop_spots, arrivals_per_min=10.0)


def corridor() -> Scenario:
    """A 12 m x 3 m corridor (drawing frame x 0..12, y 0..3), open at both ends."""
    segs: list[list[float]] = []
    segs += _hline(0.0, (-3.0, 5.0), (6.0, 15.0))
    segs += _hline(3.0, (-3.0, 15.0))
    segs += _vline(-3.0, (0.0, 3.0)) + _vline(15.0, (0.0, 3.0))
    segs += _vline(5.0, (-0.5, 0.0)) + _vline(6.0, (-0.5, 0.0)) + _hline(-0.5, (5.0, 6.0))  # niche
    segs += box_segments(8.0, 2.5, 8.8, 3.0).tolist()  # a cupboard
    world = World(segments=np.array(segs), circles=[(3.0, 2.7)], radii=[0.15],
                  walkable=[(1.0, 0.8, 11.0, 2.2)], labels=["corridor"],
                  floor=[_rect_poly(-3.0, 0.0, 15.0, 3.0), _rect_poly(5.0, -0.5, 6.0, 0.0)])
    portals = [
        PortalSpec("west", _rect_poly(-3.0, 0.0, 0.5, 3.0), (-2.0, 1.5), (0.7, 1.5)),
        PortalSpec("east", _rect_poly(11.5, 0.0, 15.0, 3.0), (14.0, 1.5), (11.3, 1.5)),
    ]
    sensors = [
        SensorSpec("sick", "sick_lms1xx", 2.0, 0.15, math.pi / 2),
        SensorSpec("hokuyo", "hokuyo_utm30lx", 10.0, 2.85, -math.pi / 2, time_offset_ms=HOKUYO_OFFSET_MS),
    ]
    return _rebase("corridor", world, sensors, portals, [(6.0, 1.5)], arrivals_per_min=8.0, warmup_s=5.0)


def room() -> Scenario:
    """An empty closed 8 m x 5 m room with one SICK: background only."""
    segs = box_segments(0.0, 0.0, 8.0, 5.0).tolist() + box_segments(5.0, 4.0, 6.0, 5.0).tolist()
    world = World(segments=np.array(segs), circles=[(2.0, 3.0)], radii=[0.2], walkable=[(1, 1, 7, 4)])
    sensors = [SensorSpec("sick", "sick_lms1xx", 0.3, 0.3, math.pi / 4)]
    return _rebase("room", world, sensors, [], [], arrivals_per_min=0.0, warmup_s=0.0)


_BUILDERS = {"hall": hall, "corridor": corridor, "room": room}


def get(name: str, **overrides) -> Scenario:
    """A fresh preset scenario with overrides applied (see the module docstring)."""
    if name not in _BUILDERS:
        raise KeyError(f"unknown preset {name!r} (expected one of {', '.join(NAMES)})")
    sc = _BUILDERS[name]()
    crowd = overrides.pop("crowd", None)
    offsets = overrides.pop("time_offsets", None) or {}
    drifts = overrides.pop("drift_ppm", None) or {}
    poses = overrides.pop("poses", None) or {}
    keep = overrides.pop("sensors", None)
    if crowd is not None:
        overrides["arrivals_per_min"] = sc.arrivals_per_min * float(crowd)
    sc = dataclasses.replace(sc, **overrides)
    ids = {s.id for s in sc.sensors}
    for sid in list(offsets) + list(drifts) + list(poses) + list(keep or []):
        if sid not in ids:
            raise KeyError(f"preset {name!r} has no sensor {sid!r} (it has {', '.join(sorted(ids))})")
    sensors = []
    for s in sc.sensors:
        x, y, yaw = (float(v) for v in poses.get(s.id, (s.x, s.y, s.yaw)))
        sensors.append(dataclasses.replace(s, x=x, y=y, yaw=yaw,
                                           time_offset_ms=float(offsets.get(s.id, s.time_offset_ms)),
                                           drift_ppm=float(drifts.get(s.id, s.drift_ppm))))
    if keep is not None:
        sensors = [s for s in sensors if s.id in keep]
    if sensors and sensors[0].time_offset_ms != 0.0:
        raise ValueError("the reference sensor's clock defines the reference: its time_offset_ms must be 0")
    sc.sensors = sensors
    return sc
