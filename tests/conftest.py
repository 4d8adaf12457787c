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
