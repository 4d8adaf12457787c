"""What a simulation runs: a world, sensors, portals and crowd parameters.

`Scenario` fields (all plain data, safe to `dataclasses.replace`):

- `name`: site name (letters, digits, '-', '_');
- `world`: the static map (`peopleflow.sim.world.World`);
- `sensors`: list of `SensorSpec`; the first is the reference (its clock is the reference
  clock, `time_offset_ms` 0, and its pose is written into the site file);
- `portals`: list of `PortalSpec` (name, polygon, spawn point where people appear and
  disappear, mouth point where they enter the open floor, weight of choosing it);
- crowd: `arrivals_per_min` (groups per minute), `group_prob` (probability an arrival is a
  group of 2-3), `stop_prob` (probability a group stops once on its way),
  `stop_s` (min, max seconds of a stop), `stop_spots` (favoured stop points, e.g. in front of
  vending machines), `walk_speed` (min, max m/s), `via_prob` (probability of a detour
  via a random point of the walkable floor), `warmup_s` (crowd simulated before t = 0 so a
  log does not start empty);
- output: `start_epoch_ms` (reference clock at t = 0), `ts_form` ("epoch" | "iso"),
  `log_form` ("raw" | "preprocessed").
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .lidar import SensorSpec
from .world import World


@dataclass
class PortalSpec:
    name: str
    polygon: list[tuple[float, float]]
    spawn: tuple[float, float]
    mouth: tuple[float, float]
    weight: float = 1.0


@dataclass
class Scenario:
    name: str
    world: World
    sensors: list[SensorSpec]
    portals: list[PortalSpec]
    arrivals_per_min: float = 10.0
    group_prob: float = 0.3
    stop_prob: float = 0.2
    stop_s: tuple[float, float] = (5.0, 60.0)
    stop_spots: list[tuple[float, float]] = field(default_factory=list)
    walk_speed: tuple[float, float] = (1.0, 1.5)
    via_prob: float = 0.5
    warmup_s: float = 20.0
    start_epoch_ms: int = 1375192800000  # 2013-07-30T14:00:00Z, like the paper's logs
    ts_form: str = "epoch"
    log_form: str = "raw"

    def sensor(self, sensor_id: str) -> SensorSpec:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise KeyError(sensor_id)
