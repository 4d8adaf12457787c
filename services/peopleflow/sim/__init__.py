"""The simulator: a site with walls, people walking on two legs, and laser sensors.

Public API:

- `presets.get(name, **overrides) -> Scenario` — built-in scenarios "hall", "corridor", "room";
- `simulate(scenario, duration_s, seed=0) -> SimResult` — in memory: scans per sensor (each
  stamped on its own clock), true sensor poses and clock offsets, truth tracks, legs, events;
- `iter_simulation(scenario, duration_s, seed=0, only=None) -> Iterator[Frame]` — the same,
  streamed frame by frame in true-time order (`only`: just these sensors' frames);
- `write_simulation(result, out_dir, ts_form="epoch", log_form="raw", include_poses=False)
  -> Path` and `write_scenario(scenario, duration_s, out_dir, seed=0, ...) -> Path` — logs in
  the contract's formats, site.toml and truth/; both return the site file path;
- `scenario_from_site(path) -> Scenario` — a site TOML with `source = "sim"` sensors and a
  [sim] table (see `peopleflow.sim.sitefile`).

Frames of reference: the site frame is the reference sensor's frame (the first sensor, at
pose (0, 0, 0)); the reference clock is the reference sensor's clock; every other sensor's
stamps satisfy t_ref = t_sensor + time_offset_ms (its true offset, in `SimResult.sensors` and
truth/calibration.json). Truth tracks are labelled with the reference scans' stamps.

Cost: about 1 ms per scan on one core (30 minutes of the two-sensor hall in ~1-1.5 min),
constant memory when streamed (`write_scenario`).

Modules: geometry (vectorised ray casting), world (static map), lidar (sensor models and
clocks), crowd (people and gait), scenario, presets, simulate, writer, sitefile.
"""

from . import presets
from .lidar import MODELS, SensorSpec
from .scenario import PortalSpec, Scenario
from .simulate import EventRow, Frame, SensorInfo, SimResult, TrackRow, iter_simulation, simulate
from .sitefile import scenario_from_site
from .world import World
from .writer import write_scenario, write_simulation

__all__ = [
    "MODELS", "EventRow", "Frame", "PortalSpec", "Scenario", "SensorInfo", "SensorSpec", "SimResult",
    "TrackRow", "World", "scenario_from_site", "iter_simulation", "presets", "simulate", "write_scenario", "write_simulation",
]
