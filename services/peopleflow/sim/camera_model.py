"""A stereo camera on the simulated robot, modelled at the output of peopleflow's vision stage.

The simulator draws legs, not pixels, so the camera is modelled where the follower meets
it: what services/vision.py makes of an image pair, one `Seen` per person measured (a
position in the reference laser's frame, and the sizes of the upper-body and face boxes
in metres). `observe(truth, rng)` gives those of one frame:

- who: people within the camera's field of view (+-30 deg about the laser's axis, the
  camera sits beside it) between 0.8 and 6 m whom the laser sees too (a person hidden
  from the laser by someone nearer is hidden from a camera beside it);
- sizes: each person's own (`person_sizes`: drawn once per person, shoulder width and
  upper-body box height, face width and height, spread as among adults), measured with a
  relative error that grows with the range as stereo's does (SIZE_NOISE at 2.5 m); the
  face only of someone facing the camera (a Haar face cascade sees frontal faces);
- where: the range with that relative error too, the bearing to 0.01 rad.

The closed loop (sim/closed_loop.py) gives the follower's tracks these features with the
vision stage's own association (vision/seen.py `give`: nearest in bearing, one person per
track), so a track on two people, or between them, gets whoever the camera
sees there, as a real camera would give it.
"""

from __future__ import annotations

import math

import numpy as np

HALF_FOV_RAD = math.radians(30.0)
RANGE_M = (0.8, 6.0)
SIZE_NOISE = 0.03  # relative error of sizes and range at 2.5 m, growing with the range
BEARING_NOISE_RAD = 0.01
# (mean, spread) among adults, metres: shoulder width, upper-body box height (head and
# shoulders), face width, face height
SIZES = ((0.45, 0.04), (0.62, 0.05), (0.15, 0.012), (0.21, 0.015))


def person_sizes(pid: int, seed: int = 0) -> tuple[float, float, float, float]:
    """One person's true sizes (body_w, body_h, face_w, face_h), the same at every call."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, int(pid), 4242]))
    return tuple(float(max(0.5 * m, rng.normal(m, s))) for m, s in SIZES)  # type: ignore[return-value]


def observe(truth: dict[str, np.ndarray], rng: np.random.Generator, seed: int = 0) -> list:
    """The people the camera measures in one frame (services.vision.Seen, laser frame)."""
    from ..vision.seen import Seen

    out = []
    for i in range(len(truth["pid"])):
        x, y = float(truth["x"][i]), float(truth["y"][i])
        r, b = math.hypot(x, y), math.atan2(y, x)
        if abs(b) > HALF_FOV_RAD or not RANGE_M[0] <= r <= RANGE_M[1] or int(truth["beams"][i]) == 0:
            continue
        rel = SIZE_NOISE * r / 2.5
        bw, bh, fw, fh = (s * (1.0 + rel * rng.standard_normal()) for s in person_sizes(int(truth["pid"][i]), seed))
        features = {"body_w": bw, "body_h": bh}
        # facing the camera: the heading within 90 deg of the direction back to the sensor
        if math.cos(float(truth["heading"][i]) - math.atan2(-y, -x)) > 0.0:
            features.update(face_w=fw, face_h=fh)
        rm = r * (1.0 + rel * rng.standard_normal())
        bm = b + BEARING_NOISE_RAD * rng.standard_normal()
        out.append(Seen(rm * math.cos(bm), rm * math.sin(bm), features))
    return out
