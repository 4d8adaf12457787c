"""`detector = "boosted"` in the site file (interfaces.md section 5): `model = "PATH"` names the
leg model for a recording, `leg_model` for any sensor, and the default is the shipped one."""

from __future__ import annotations

import pytest

from peopleflow.algorithms.detectors import BoostedDetector, default_model_path
from peopleflow.algorithms.pipeline import Params
from peopleflow.config import SiteError, parse_site
from peopleflow.stages import sensor_stages


def site(tmp_path, **sensor):
    bag = tmp_path / "robot.bag"
    bag.write_bytes(b"")
    raw = {"site": {"name": "b"}, "sensor": [{"id": "front", "source": f"rosbag:{bag.name}", "topic": "/scan",
                                              "detector": "boosted", **sensor}]}
    return parse_site(raw, tmp_path / "site.toml", check_files=True)


def test_model_path_names_the_leg_model_of_a_recording(tmp_path):
    (tmp_path / "legs.json").write_text("{}")
    s = site(tmp_path, model="legs.json").sensors[0]
    assert s.leg_model == tmp_path / "legs.json" and s.model == "laserscan"


def test_leg_model_beside_a_sensor_model_and_the_shipped_default(tmp_path):
    (tmp_path / "m.json").write_text("{}")
    assert site(tmp_path, model="laserscan", leg_model="m.json").sensors[0].leg_model == tmp_path / "m.json"
    s = site(tmp_path, model="laserscan")
    assert s.sensors[0].leg_model is None
    (stage,) = sensor_stages(s, Params.from_site(s), {}, {}).values()
    assert isinstance(stage.detector, BoostedDetector)
    assert default_model_path().is_file()


@pytest.mark.parametrize(("sensor", "says"), [
    ({"model": "nothere.json"}, "leg model not found"),
    ({"model": "laserscan", "leg_model": "nothere.json"}, "leg model not found"),
    ({"model": "laserscan", "leg_model": "m.json", "detector": "segments"}, "leg_model is for detector"),
])
def test_bad_leg_models_are_one_line(tmp_path, sensor, says):
    (tmp_path / "m.json").write_text("{}")
    with pytest.raises(SiteError, match=says):
        site(tmp_path, **sensor)


def test_model_path_on_a_text_log_asks_for_leg_model(tmp_path):
    log = tmp_path / "hokuyo.txt"
    log.write_text("")
    raw = {"site": {"name": "b"}, "sensor": [{"id": "h", "source": f"file:{log.name}", "model": "legs.json",
                                              "detector": "boosted"}]}
    with pytest.raises(SiteError, match="leg_model"):
        parse_site(raw, tmp_path / "site.toml", check_files=False)


def test_the_site_file_knows_every_detector():
    from peopleflow import config
    from peopleflow.algorithms.detectors import DETECTORS

    assert set(config.DETECTORS) == set(DETECTORS)  # two lists (config must not import numpy): one set
