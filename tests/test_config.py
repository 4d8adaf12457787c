"""The site file: parsed per the contract; a bad one stops a command with one line and status 2."""

from __future__ import annotations

import math
import subprocess
import textwrap

import pytest

from busutil import PEOPLEFLOW
from peopleflow.config import SiteError, load_site

GOOD = """
[site]
name = "hall"

[[sensor]]
id = "sick"
model = "sick_lms1xx"
source = "file:logs/SICK1.csv"
pose = { x = 0.0, y = 0.0, yaw = 0.0 }

[[sensor]]
id = "hokuyo"
model = "hokuyo_utm30lx"
source = "file:logs/HOK1.txt"
angle_increment_deg = 0.5
beams = 361

[[portal]]
name = "west"
polygon = [[-1.0, -3.0], [0.5, -3.0], [0.5, 3.0], [-1.0, 3.0]]

[calibration]
file = "calibration.json"
"""


def write_site(tmp_path, text, logs=("SICK1.csv", "HOK1.txt")):
    (tmp_path / "logs").mkdir(exist_ok=True)
    for name in logs:
        (tmp_path / "logs" / name).write_text("")
    p = tmp_path / "site.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_contract_example_parses_with_defaults_and_overrides(tmp_path):
    site = load_site(write_site(tmp_path, GOOD))
    assert site.name == "hall" and site.reference.id == "sick"
    sick, hok = site.sensors
    assert sick.beams == 1081 and math.isclose(math.degrees(sick.angle_min), -135.0)
    assert math.isclose(math.degrees(sick.angle_increment), 0.25)
    assert hok.beams == 361 and math.isclose(math.degrees(hok.angle_increment), 0.5)
    assert math.isclose(math.degrees(hok.angle_min), -90.0)
    assert hok.pose is None, "an omitted pose is left for calibrate"
    assert sick.path == (tmp_path / "logs" / "SICK1.csv").resolve(), "paths resolve against the site file's folder"
    assert site.calibration_file == tmp_path / "calibration.json"
    assert site.portals[0].name == "west" and len(site.portals[0].polygon) == 4
    assert sick.detector == "background"


@pytest.mark.parametrize(
    "change, expect",
    [
        (("sick_lms1xx", "sick_lms9000", 1), "unknown sensor model 'sick_lms9000'"),
        (("file:logs/HOK1.txt", "file:logs/missing.txt", 1), "source file not found"),
        (('name = "hall"', 'name = "a hall"', 1), "site name"),
        (('[[portal]]', '[[portal', 1), "invalid TOML"),
        (('id = "hokuyo"', 'id = "sick"', 1), "used twice"),
    ],
)
def test_bad_site_files_name_file_and_problem(tmp_path, change, expect):
    old, new, count = change
    p = write_site(tmp_path, GOOD.replace(old, new, count))
    with pytest.raises(SiteError) as e:
        load_site(p)
    assert str(p) in str(e.value) and expect in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("command", [["run", "{site}", "--out", "{out}"], ["calibrate", "{site}", "--out", "{out}/c.json"]])
def test_cli_stops_with_one_line_and_status_2(tmp_path, command):
    p = write_site(tmp_path, GOOD.replace("sick_lms1xx", "sick_lms9000"))
    argv = [a.format(site=p, out=tmp_path / "out") for a in command]
    r = subprocess.run([PEOPLEFLOW, *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown sensor model" in lines[0] and str(p) in lines[0]
    assert not (tmp_path / "out").exists(), "nothing starts on a bad site file"


def test_missing_site_file(tmp_path):
    r = subprocess.run([PEOPLEFLOW, "run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not found" in r.stderr


def test_invalid_calibration_file_stops_run_with_one_line(tmp_path):
    p = write_site(tmp_path, GOOD)
    (tmp_path / "calibration.json").write_text('{"reference": "sick", "sensors": {"sick": {"x": "left"}}}')
    r = subprocess.run([PEOPLEFLOW, "run", str(p), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "calibration.json" in lines[0] and "x must be a finite number" in lines[0]
