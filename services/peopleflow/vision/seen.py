"""People measured by a camera, given to the follower's tracks (pure).

A `Seen` is one person the vision stage measured in a stereo pair (services/vision.py) or
the simulated camera gave (sim/camera_model.py): a position in the reference laser's frame
and sizes in metres. `give(views, images)` hands each track of a frame the person nearest
in bearing of each image (one person per track, within BEARING_GATE_RAD and RANGE_GATE_M),
as its appearance features and where the camera saw it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from ..algorithms.follower import TrackView

BEARING_GATE_RAD = math.radians(8.0)  # about a person's width at 3 m
RANGE_GATE_M = 1.0  # stereo range at a few metres is good to a few decimetres; a person behind is not the one


@dataclass(frozen=True)
class Seen:
    """One person measured in an image, in the reference laser's frame."""

    x: float
    y: float
    features: dict[str, float]

    @property
    def bearing(self) -> float:
        return math.atan2(self.y, self.x)

    @property
    def range(self) -> float:
        return math.hypot(self.x, self.y)


def associate(people: Sequence[Seen], views: Sequence[TrackView]) -> dict[int, Seen]:
    """track index -> the person given to it: the nearest pairs in bearing first, one each."""
    pairs = []
    for i, p in enumerate(people):
        for j, t in enumerate(views):
            d = abs(math.remainder(p.bearing - math.atan2(t.y, t.x), math.tau))
            if d <= BEARING_GATE_RAD and abs(p.range - math.hypot(t.x, t.y)) <= RANGE_GATE_M:
                pairs.append((d, i, j))
    out: dict[int, Seen] = {}
    used: set[int] = set()
    for _d, i, j in sorted(pairs):
        if i not in used and j not in out:
            used.add(i)
            out[j] = people[i]
    return out


def give(views: list[TrackView], images: Iterable[Sequence[Seen]]) -> tuple[list[TrackView], int]:
    """The views with what the cameras saw of them (features merged over the images, the
    position from the nearest camera's view), and how many views were given something."""
    features: dict[int, dict[str, float]] = {}
    where: dict[int, tuple[float, float]] = {}
    for people in images:
        for j, seen in associate(people, views).items():
            features.setdefault(j, {}).update(seen.features)
            if j not in where or seen.range < math.hypot(*where[j]):
                where[j] = (seen.x, seen.y)
    out = [dataclasses.replace(v, features={**v.features, **features[j]}, vision_xy=where[j]) if j in where else v
           for j, v in enumerate(views)]
    return out, len(where)
