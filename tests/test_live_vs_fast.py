"""Live is the product: `run` at recorded speed tracks as well as `run --fast` on the same
data (live frames wait, bounded, for the scan of each sensor nearest to them, as --fast
frames do). tools/bench_live.py prints the same comparison at 2 and 8 lasers."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from bench_live import compare  # noqa: E402


@pytest.mark.slow
def test_live_tracks_as_well_as_fast_on_the_hall(tmp_path, monkeypatch):
    fast, live = compare("hall", 30.0, 1, tmp_path)
    f, v = fast["score"], live["score"]
    assert f.gt > 150 and f.mota > 0.5, f  # people were there and tracked
    assert v.mota >= f.mota - 0.01, (f, v, live["load"])
    # a load burst on a shared machine may cut one bounded wait short: no more than one switch more
    assert v.id_switches <= f.id_switches + 1, (f, v, live["load"])
