"""Shared test helpers. Keep small: other suites append their own fixtures below."""

from __future__ import annotations

from pathlib import Path

import pytest

from peopleflow import jit

# before any test module imports a kernel: numba reads its cache folder at its own import
jit.configure_cache()

REPO = Path(__file__).resolve().parents[1]
# The real recordings live beside the repository (<x>/main and <x>/shared), never inside it.
SHARED_DATA = REPO.parent / "shared" / "data"
SHARED_DATA_MISSING = "../shared/data not present (real recordings are only in CI and the developers' tree)"


def shared_data_path() -> Path:
    """The real-data folder, or skip the calling test with a clear reason."""
    if not SHARED_DATA.is_dir():
        pytest.skip(SHARED_DATA_MISSING)
    return SHARED_DATA


@pytest.fixture
def shared_data() -> Path:
    return shared_data_path()


# Suites whose processes run in real time (live runs, fake sensors over TCP), and single tests
# marked `realtime` in other suites: `make test` runs them one after another on one
# pytest-xdist worker, so at most one real-time run shares the two cores with the other
# worker's CPU-bound tests (two live runs at once would each see late scans, and their
# figures would depend on the other's load). --fast runs are flow-controlled: load only slows them.
REALTIME_SUITES = {
    "test_disk_full", "test_capture_exactly_once", "test_status", "test_live_vs_fast", "test_driver_service",
    "test_drivers_sick", "test_drivers_hokuyo", "test_recorder", "test_recover", "test_soak",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # every other suite is a group of its own, so its module fixtures (a simulated site, a
    # golden run) are made once, on one worker
    for item in items:
        stem = item.path.stem
        live = stem in REALTIME_SUITES or item.get_closest_marker("realtime") is not None
        item.add_marker(pytest.mark.xdist_group("realtime" if live else stem))
