"""Run a scenario: every sensor's scans on its own clock, plus the ground truth.

- `iter_simulation(scenario, duration_s, seed=0) -> Iterator[Frame]` streams one `Frame` per
  scan in true-time order (all sensors interleaved); constant memory, used by the writer.
- `simulate(scenario, duration_s, seed=0) -> SimResult` collects everything in memory
  (fine for ~10 minutes of the hall).

A `Frame` holds `t_ns` (true time in ns, `start_epoch_ms` + t: the reference clock unless
the reference sensor is given a drift), the
`sensor` id, the `Scan` (its `stamp_ns` on THAT sensor's clock, whole ms), `hits` (per beam,
the person id whose leg it hit, 0 = none), `events` (truth events since the previous
frame) and, for frames of the reference sensor only, `truth` (a crowd snapshot: arrays pid,
x, y, vx, vy, heading, stopped, legs, beams) taken at the acquisition time and labelled with the
reference scan's own stamp, so truth rows join tracker output row by row.

`SimResult` fields: `scans` {sensor id: [Scan]}, `sensors` [SensorInfo], `truth_tracks`
[TrackRow], `truth_legs` [(t_ms, track_id, leg, x, y)], `truth_events` [EventRow],
`portals` [PortalSpec], `world` (the static map), `scenario`, `duration_s`, `seed`.
`SensorInfo(id, model, x, y, yaw, time_offset_ms, rate_hz, drift_ppm, beams, angle_min,
angle_increment, range_max)`: true pose in the site frame; t_ref = t_sensor + time_offset_ms.
`TrackRow(t_ms, track_id, x, y, vx, vy, heading, state, t_ns, legs, beams)` (legs: left, right
(x, y); beams: returns on the person's legs in the latest scan of every sensor, 0 = unseen) and
`EventRow(t_ms, track_id, event, x, y, angle, portal)` mirror tracks.csv and events.csv
(t_ms on the reference clock, in the reference log's epoch).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from ..io.records import Scan
from .crowd import Crowd, TruthEvent
from .lidar import Lidar
from .scenario import PortalSpec, Scenario
from .world import World


@dataclass(frozen=True)
class SensorInfo:
    id: str
    model: str
    x: float
    y: float
    yaw: float
    time_offset_ms: float
    rate_hz: float
    drift_ppm: float
    beams: int
    angle_min: float
    angle_increment: float
    range_max: float


@dataclass(frozen=True)
class TrackRow:
    t_ms: float
    track_id: int
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    state: str
    t_ns: int = 0  # the same instant in ns (the reference scan's stamp)
    legs: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))  # left, right
    beams: int = -1  # returns on this person's legs in the latest scan of every sensor (0 = unseen)


@dataclass(frozen=True)
class EventRow:
    t_ms: float
    track_id: int
    event: str
    x: float
    y: float
    angle: float
    portal: str


@dataclass
class Frame:
    t_ns: int
    sensor: str
    scan: Scan
    hits: np.ndarray
    events: list[EventRow]
    truth: dict[str, np.ndarray] | None = None


@dataclass
class SimResult:
    scenario: Scenario
    duration_s: float
    seed: int
    sensors: list[SensorInfo]
    portals: list[PortalSpec]
    world: World
    scans: dict[str, list[Scan]] = field(default_factory=dict)
    truth_tracks: list[TrackRow] = field(default_factory=list)
    truth_legs: list[tuple[float, int, int, float, float]] = field(default_factory=list)
    truth_events: list[EventRow] = field(default_factory=list)

    @property
    def reference(self) -> SensorInfo:
        return self.sensors[0]


def sensor_infos(scenario: Scenario) -> list[SensorInfo]:
    return [SensorInfo(s.id, s.model, s.x, s.y, s.yaw, float(s.time_offset_ms), float(s.rate_hz),
                       float(s.drift_ppm), int(s.beams), s.angle_min, s.angle_increment, float(s.range_max))
            for s in scenario.sensors]


def _event_row(e: TruthEvent, ref: Lidar) -> EventRow:
    # On the reference clock (exactly the true time unless the reference itself drifts).
    return EventRow(round(ref.clock_ms(e.t_s), 3), e.track_id, e.event, e.x, e.y, e.angle, e.portal)


def iter_simulation(scenario: Scenario, duration_s: float, seed: int = 0,
                    only: Iterable[str] | None = None) -> Iterator[Frame]:
    """Stream the scans of every sensor in true-time order (see the module docstring).

    `only`: yield frames of these sensors alone (e.g. one simulated driver per sensor). The
    crowd still moves at every sensor's scan times, so each sensor sees exactly what it sees
    in the full run; truth `beams` then counts the returns of the yielded sensors only."""
    if not scenario.sensors:
        raise ValueError(f"scenario {scenario.name!r} has no sensor")
    wanted = None if only is None else set(only)
    if wanted is not None and not wanted <= {s.id for s in scenario.sensors}:
        raise KeyError(f"scenario {scenario.name!r} has no sensor {sorted(wanted - {s.id for s in scenario.sensors})}")
    ss = np.random.SeedSequence(seed)
    crowd_seed, *sensor_seeds = ss.spawn(1 + len(scenario.sensors))
    crowd_rng = np.random.default_rng(crowd_seed)
    crowd = Crowd(scenario, crowd_rng, start_s=-float(scenario.warmup_s))
    crowd.advance(0.0)  # warm-up: people already in the scene at t = 0, their events not reported
    lidars = [Lidar(spec, scenario.world, scenario.start_epoch_ms, np.random.default_rng(sd))
              for spec, sd in zip(scenario.sensors, sensor_seeds, strict=True)]
    heap: list[tuple[float, int, int]] = []
    phases = []
    for k, lid in enumerate(lidars):
        phase = lid.spec.phase_s
        if phase is None:
            # Sensors are not synchronised: each starts at its own point of its period.
            phase = float(lid.rng.uniform(0.0, lid.spec.period_s))
        phases.append(phase)
        heapq.heappush(heap, (phase, k, 0))
    epoch = scenario.start_epoch_ms
    pending_events: list[EventRow] = []
    written = [0] * len(lidars)  # scans yielded per sensor: the 1-based line in its log
    latest_hits: list[dict[int, int]] = [{} for _ in lidars]  # person id -> beams, latest scan
    ref_id = scenario.sensors[0].id
    while heap:
        t, k, i = heapq.heappop(heap)
        if t >= duration_s:
            continue
        lid = lidars[k]
        heapq.heappush(heap, (phases[k] + lid.spec.period_s * (i + 1), k, i + 1))
        events = [_event_row(e, lidars[0]) for e in crowd.advance(t)]
        if lid.spec.scan_drop > 0 and lid.rng.random() < lid.spec.scan_drop:
            pending_events.extend(events)
            continue
        written[k] += 1
        if wanted is not None and lid.spec.id not in wanted:
            pending_events.extend(events)
            continue
        events = pending_events + events
        pending_events = []
        centres, radii, owner = crowd.leg_circles()
        ranges, hit = lid.measure(centres, radii)
        hits = np.where(hit >= 0, owner[np.maximum(hit, 0)] if len(owner) else 0, 0)
        spec = lid.spec
        scan = Scan(stamp_ns=lid.stamp_ns(t), angle_min=spec.angle_min, angle_increment=spec.angle_increment,
                    ranges=ranges, range_max=float(spec.range_max), range_min=float(spec.range_min), line=written[k])
        # Returns per person: a leg circle's index // 2 is its owner's row in the crowd.
        per_row = np.bincount(hit[hit >= 0] // 2, minlength=len(owner) // 2)
        latest_hits[k] = dict(zip(owner[::2].tolist(), per_row.tolist(), strict=True))
        truth = None
        if spec.id == ref_id:
            truth = crowd.snapshot()
            truth["beams"] = np.array([sum(h.get(int(p), 0) for h in latest_hits) for p in truth["pid"]],
                                      dtype=np.int64)
        yield Frame(t_ns=int(round((epoch + t * 1000.0) * 1e6)), sensor=spec.id, scan=scan, hits=hits,
                    events=events, truth=truth)


def truth_rows(frame: Frame) -> tuple[list[TrackRow], list[tuple[float, int, int, float, float]]]:
    """The truth track rows and leg rows of a reference frame (empty for other frames)."""
    if frame.truth is None:
        return [], []
    ns = frame.scan.stamp_ns
    # Exact integer milliseconds when the stamp is whole (floats lose them beyond 2**53 ns).
    t_ms = ns // 1_000_000 if ns % 1_000_000 == 0 else ns / 1e6
    tr = frame.truth
    lg = tr["legs"].tolist()
    rows = [TrackRow(t_ms, int(p), float(x), float(y), float(vx), float(vy), float(h), "stop" if st else "walk",
                     ns, (tuple(lg[j][0]), tuple(lg[j][1])), int(b))
            for j, (p, x, y, vx, vy, h, st, b) in enumerate(zip(tr["pid"], tr["x"], tr["y"], tr["vx"], tr["vy"],
                                                                 tr["heading"], tr["stopped"], tr["beams"],
                                                                 strict=True))]
    legs = [(t_ms, int(p), leg, float(tr["legs"][j, leg, 0]), float(tr["legs"][j, leg, 1]))
            for j, p in enumerate(tr["pid"]) for leg in (0, 1)]
    return rows, legs


def simulate(scenario: Scenario, duration_s: float, seed: int = 0) -> SimResult:
    """Run the scenario for duration_s seconds in memory (see the module docstring)."""
    res = SimResult(scenario=scenario, duration_s=float(duration_s), seed=seed,
                    sensors=sensor_infos(scenario), portals=list(scenario.portals), world=scenario.world,
                    scans={s.id: [] for s in scenario.sensors})
    for fr in iter_simulation(scenario, duration_s, seed):
        res.scans[fr.sensor].append(fr.scan)
        res.truth_events.extend(fr.events)
        rows, legs = truth_rows(fr)
        res.truth_tracks.extend(rows)
        res.truth_legs.extend(legs)
    return res
