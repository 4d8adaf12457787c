"""numba's set-up: done by the entry points (not at import of the pure algorithms), one
cache folder per version of the kernels' sources under any cache folder, and no live
frame that compiles once the services have warmed up."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from busutil import REPO


def _python(code: str, **env: str) -> str:
    environ = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    r = subprocess.run([sys.executable, "-c", code], env={**environ, **env}, cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip()


def test_importing_the_algorithms_sets_nothing_up():
    code = "import os, peopleflow.algorithms; print(os.environ.get('NUMBA_CACHE_DIR'))"
    assert _python(code) == "None"


def test_a_users_cache_folder_keeps_a_folder_per_version_of_the_sources(tmp_path):
    from peopleflow import jit

    mine = f"numba-{jit.kernels_hash()}"
    assert jit.cache_dir({"NUMBA_CACHE_DIR": str(tmp_path)}) == str(tmp_path / mine)
    # a child process inherits the folder its parent chose: the same one, not one inside it
    assert jit.cache_dir({"NUMBA_CACHE_DIR": str(tmp_path / mine)}) == str(tmp_path / mine)
    assert jit.cache_dir({"NUMBA_CACHE_DIR": str(tmp_path / "numba-0123456789ab")}) == str(tmp_path / mine)


def test_the_cache_goes_to_the_users_cache_when_the_package_is_read_only(tmp_path, monkeypatch):
    from peopleflow import jit

    mine = f"numba-{jit.kernels_hash()}"
    assert jit.cache_dir({}) == str(jit.ALGORITHMS / "__pycache__" / mine)
    monkeypatch.setattr(jit, "_writable", lambda folder: False)
    assert jit.cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == str(tmp_path / "peopleflow" / mine)


def test_the_command_line_sets_the_cache_up_before_anything_loads_numba(tmp_path):
    code = ("import contextlib, os, sys; from peopleflow import cli\n"
            "with contextlib.suppress(SystemExit): cli.main(['--help'])\n"
            "print(os.environ['NUMBA_CACHE_DIR'], 'numba' in sys.modules, file=sys.stderr)")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)})
    folder, loaded = r.stderr.split()
    from peopleflow import jit

    assert folder == str(tmp_path / f"numba-{jit.kernels_hash()}") and loaded == "False"


def _signatures() -> dict[str, int]:
    from numba.core.registry import CPUDispatcher

    from peopleflow.algorithms import fusion, meanshift, people, tracker

    return {f"{m.__name__}.{name}": len(d.signatures) for m in (meanshift, people, fusion, tracker)
            for name, d in vars(m).items() if isinstance(d, CPUDispatcher)}


def _frames_of_every_shape() -> None:
    """What live frames hand the kernels: empty frames, one person, many, float32 points
    from the wire, read-only buffers, int-valued poses and settings, a mobile sensor's poses."""
    from peopleflow import messages
    from peopleflow.algorithms import fusion, meanshift, people
    from peopleflow.algorithms.people import ClusterParams, Leg, Person
    from peopleflow.algorithms.tracker import Tracker

    rng = np.random.default_rng(3)
    legs = (rng.normal(0, 0.03, (40, 2)) + np.repeat([[0, 0], [0.3, 0], [2, 1], [2.2, 1.1]], 10, axis=0))
    wire = messages.points_array(messages.points_bytes(legs))  # float32, read-only
    ro64 = np.frombuffer(legs.tobytes(), dtype=np.float64).reshape(-1, 2)  # float64, read-only
    for pts in (np.zeros((0, 2)), legs[:1], legs[:10], legs, wire, ro64, legs[::2], legs.T.copy().T):
        people.cluster_legs_frames([pts, pts[:3]], [None, np.ones(len(pts[:3]), np.float32)],
                                   [None, None], [(), ()])
        meanshift.mean_shift(pts, 1)
    whole = ClusterParams(person_bandwidth_m=1, max_leg_distance_m=1, prior_gate_m=1)
    one = [Leg(0.0, 0.0, 4, 1.0)]
    pair = [Leg(0.0, 0.0, 4, 1.0), Leg(0.3, 0.0, 4, 1.0)]
    for p in (None, whole):
        for lg in (one, pair, pair * 5):
            people.group_legs_frames([lg, []], p)
            for priors in (np.zeros((0, 2)), np.array([[0.1, 0.0]], np.float32), np.array([[0, 0], [5, 5]])):
                people.group_legs(lg, p, priors=priors)
    pose = fusion.compose((np.float64(1.0), 2.0, 0.5), (0.1, 0.0, 0.0))  # a mobile sensor's pose
    binned, inc = fusion.FreeSpace.bin_ranges(np.full((1, 541), 4.0, np.float32), 0.0087)
    spaces = [fusion.FreeSpace(*pose, -2.3, inc, binned[0]),
              fusion.FreeSpace(0, 0, 0, -2, 1, np.full(5, 4.0)),  # ints, float64 ranges
              fusion.FreeSpace(np.float32(0.5), 0.0, 0.0, np.float32(-1.0), 0.01,
                               messages.f32_array(messages.f32_bytes(np.full(200, 3.0)))[10:110])]
    for xy in (np.zeros((0, 2)), np.array([[1.0, 0.0]], np.float32), legs, ro64, legs[::3]):
        fusion.visible(spaces, xy)
    tr = Tracker()
    frames = [[], [Person(0.0, 0.0, 1.0, [])], [Person(0, 0, 1, [(0, 0.1)])],
              [Person(0.05, 0.0, 0.9, [(0.0, 0.1), (0.1, -0.1)]), Person(1.0, 1.0, 1.0, [(1.0, 1.0)])], []]
    for k in range(40):
        tr.step(k * 40_000_000, frames[k % len(frames)], (lambda xy: fusion.visible(spaces, xy)) if k % 2 else None)
    tr.flush()
    tr.flush()


@pytest.mark.timeout(600)  # the first run on a machine compiles every kernel (make install does it once)
def test_no_live_frame_compiles_after_the_services_warm_up():
    from peopleflow.algorithms import fusion, people, tracker

    tracker.warm_up()  # what the tracking service runs at start
    fusion.warm_up()
    people.warm_up()  # fusion's
    before = _signatures()
    _frames_of_every_shape()
    after = _signatures()
    assert after == before, {k: (before[k], after[k]) for k in after if after[k] != before[k]}
