"""The site file: parsed per the contract; a bad one stops a command with one line and status 2."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import pytest

from busutil import PEOPLEFLOW, free_port, isolated_env
from peopleflow.algorithms.params import from_dict
from peopleflow.config import (
    SCHEMA,
    RecorderConfig,
    SiteError,
    Table,
    _resolve,
    field_types,
    load_site,
)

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
    # a scan in each log: run checks that every log holds one before it reads the calibration
    (tmp_path / "logs" / "SICK1.csv").write_text("1375192800000;" + ";".join(["5000"] * 1081) + "\n")
    (tmp_path / "logs" / "HOK1.txt").write_text("1375192800000 " + " ".join(["5000"] * 361) + "\n")
    (tmp_path / "calibration.json").write_text('{"reference": "sick", "sensors": {"sick": {"x": "left"}}}')
    r = subprocess.run([PEOPLEFLOW, "run", str(p), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "calibration.json" in lines[0] and "x must be a finite number" in lines[0]


# ---------------------------------------------------------------- strict site files

SIM_SENSORS = GOOD.replace('source = "file:logs/SICK1.csv"', 'source = "sim"').replace(
    'source = "file:logs/HOK1.txt"', 'source = "sim"\npose = { x = 8.0, y = 0.0, yaw = 3.1 }')


def site_error(tmp_path, text) -> str:
    p = write_site(tmp_path, text)
    with pytest.raises(SiteError) as e:
        load_site(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg, "one line that starts with the file"
    return msg


@pytest.mark.parametrize("text, expect", [
    (GOOD.replace("[calibration]", "[calibraton]"), "unknown table [calibraton] (did you mean [calibration]?)"),
    (GOOD.replace("[[portal]]", "[[portals]]"), "unknown table [[portals]] (did you mean [[portal]]?)"),
    (GOOD + "[recorder]\nflush = 2.0\n", "[recorder] unknown key 'flush' (did you mean 'flush_s'?)"),
    (SIM_SENSORS + "[sim]\nwalk_sped = [1.0, 1.4]\n", "[sim] unknown key 'walk_sped' (did you mean 'walk_speed'?)"),
    (GOOD.replace("yaw = 0.0 }", "xx = 1.0 }"), "[[sensor]] 'sick': pose: unknown key 'xx' (did you mean 'x'?)"),
    (GOOD.replace('model = "hokuyo_utm30lx"', 'modle = "hokuyo_utm30lx"'),
     "[[sensor]] 'hokuyo': unknown key 'modle' (did you mean 'model'?)"),
    (GOOD.replace("polygon =", "polygn ="), "[[portal]] 'west': unknown key 'polygn' (did you mean 'polygon'?)"),
    (GOOD.replace('name = "hall"', 'nme = "hall"'), "[site] unknown key 'nme' (did you mean 'name'?)"),
    (GOOD.replace('file = "calibration.json"', 'motoin = "fixed"'),
     "[calibration] unknown key 'motoin' (did you mean 'motion'?)"),
    (GOOD + '[bus]\nendpont = "tcp/127.0.0.1:7447"\n', "[bus] unknown key 'endpont' (did you mean 'endpoint'?)"),
    (GOOD + "[tracking]\ngate = 0.8\n", "[tracking] unknown key 'gate' (did you mean 'gate_m'?)"),
    (GOOD + "[clustering]\nleg_bandwith_m = 0.2\n",
     "[clustering] unknown key 'leg_bandwith_m' (did you mean 'leg_bandwidth_m'?)"),
    (GOOD + "[events]\nportal_margin = 0.2\n", "[events] unknown key 'portal_margin' (did you mean 'portal_margin_m'?)"),
    (GOOD + "[timesync]\nperiod = 2.0\n", "[timesync] unknown key 'period' (did you mean 'period_s'?)"),
    (GOOD + "[fusion]\nwindow = 50.0\n", "[fusion] unknown key 'window' (did you mean 'window_ms'?)"),
    (GOOD + "[fusion.forground]\nk_sigma = 2.0\n", "[fusion] unknown key 'forground' (did you mean 'foreground'?)"),
    (GOOD + "[fusion.foreground]\nk_sigm = 2.0\n",
     "[fusion.foreground] unknown key 'k_sigm' (did you mean 'k_sigma'?)"),
    (GOOD + "[fusion.segments]\njump = 0.2\n", "[fusion.segments] unknown key 'jump' (did you mean 'jump_m'?)"),
    (GOOD + "[driver]\nbaud = 9600\n", "[driver] unknown key 'baud' (did you mean 'baudrate'?)"),
    (GOOD + "[driver.hokuyo]\nclustr = 2\n", "[driver.hokuyo] unknown key 'clustr' (did you mean 'cluster'?)"),
    (GOOD + "[driver.hokuyoo]\ncluster = 2\n", "[driver] unknown sensor 'hokuyoo' (did you mean 'hokuyo'?)"),
])
def test_unknown_tables_and_keys_name_the_nearest_valid_one(tmp_path, text, expect):
    assert expect in site_error(tmp_path, text)


def test_an_unknown_key_with_nothing_close_lists_the_valid_keys(tmp_path):
    msg = site_error(tmp_path, GOOD + "[recorder]\nqqq = 1\n")
    assert "[recorder] unknown key 'qqq' (expected one of 'flush_s', 'rotate_mb'" in msg and "'fsync'" in msg


@pytest.mark.parametrize("text, expect", [
    (GOOD + '[recorder]\nfsync = "false"\n', '[recorder] fsync: expected true or false, got "false"'),
    (GOOD + '[tracking]\nregroup = "false"\n', '[tracking] regroup: expected true or false, got "false"'),
    (GOOD + '[timesync]\nrefine = 1\n', "[timesync] refine: expected true or false, got 1"),
    (GOOD + '[tracking]\ngate_m = "0.7"\n', '[tracking] gate_m: expected a number, got "0.7"'),
    (GOOD + "[driver.hokuyo]\ncluster = 2.5\n", "[driver.hokuyo] cluster: expected an integer, got 2.5"),
    (GOOD + "[fusion.foreground]\nupdate = 0\n", "[fusion.foreground] update: expected true or false, got 0"),
    (GOOD + '[bus]\nconnect = "tcp/10.0.0.2:7447"\n', '[bus] connect: expected a list of strings, got "tcp/10.0.0.2:7447"'),
    (GOOD.replace("beams = 361", 'beams = "361"'), "[[sensor]] 'hokuyo': beams: expected an integer, got \"361\""),
    (GOOD.replace("yaw = 0.0 }", 'yaw = "north" }'), "[[sensor]] 'sick': pose: yaw: expected a number"),
    (GOOD.replace('name = "west"', 'name = "west"\nspawn = [0.0, 1.0, 2.0]'),
     "[[portal]] 'west': spawn: expected a list of 2 numbers, got [0.0, 1.0, 2.0]"),
    (SIM_SENSORS + "[sim]\nwalls = [[1, 2, 3]]\n", "[sim] walls: expected a list of lists of 4 numbers"),
])
def test_values_are_type_checked(tmp_path, text, expect):
    assert expect in site_error(tmp_path, text)


def test_a_missing_required_key_says_what_it_takes_and_a_near_miss_comes_first(tmp_path):
    msg = site_error(tmp_path, GOOD.replace('model = "hokuyo_utm30lx"\n', ""))
    assert "[[sensor]] 'hokuyo': missing key 'model' (expected one of sick_lms1xx, hokuyo_utm30lx, laserscan)" in msg
    assert "[[sensor]] #2: missing key 'id'" in site_error(tmp_path, GOOD.replace('id = "hokuyo"\n', ""))
    assert "[[sensor]] 'sick': missing key 'source'" in site_error(tmp_path, GOOD.replace('source = "file:logs/SICK1.csv"\n', ""))
    msg = site_error(tmp_path, GOOD.replace('source = "file:logs/HOK1.txt"', 'sorce = "file:logs/HOK1.txt"'))
    assert "[[sensor]] 'hokuyo': unknown key 'sorce' (did you mean 'source'?)" in msg


def test_sim_only_keys_need_a_simulated_sensor(tmp_path):
    msg = site_error(tmp_path, GOOD.replace("beams = 361", "beams = 361\ntime_offset_ms = 20.0"))
    assert "[[sensor]] 'hokuyo': time_offset_ms is for simulated sensors only" in msg
    text = SIM_SENSORS.replace("yaw = 3.1 }", "yaw = 3.1 }\ntime_offset_ms = 20.0\ndrift_ppm = 3")
    load_site(write_site(tmp_path, text + "[sim]\nwalk_speed = [1, 1.5]\nstart_epoch_ms = 1.0e12\n"))


def test_every_table_loads_with_valid_keys_and_the_values_reach_their_readers(tmp_path):
    text = GOOD + textwrap.dedent("""
        [bus]
        connect = ["tcp/10.0.0.2:7447"]
        multicast_scouting = false
        [recorder]
        flush_s = 2
        fsync = true
        zstd_level = 5.0
        foxglove = false
        [fusion]
        window_ms = 50
        [fusion.foreground]
        k_sigma = 2
        learn_scans = 10
        [fusion.segments]
        jump_m = 0.2
        [clustering]
        min_leg_points = 3
        [tracking]
        regroup = false
        [events]
        portal_margin_m = 0.5
        [timesync]
        refine = true
        [driver]
        cluster = 2
        [driver.hokuyo]
        intensities = true
        """)
    site = load_site(write_site(tmp_path, text))
    assert site.recorder == RecorderConfig(flush_s=2.0, fsync=True, zstd_level=5, foxglove=False)
    assert site.bus.connect == ("tcp/10.0.0.2:7447",)
    from peopleflow.algorithms.tracker import TrackerParams
    from peopleflow.drivers.common import DriverOptions

    assert from_dict(TrackerParams, site.params("tracking")).regroup is False
    assert DriverOptions.from_params(site.params("driver"), "hokuyo").intensities is True


def test_from_dict_refuses_a_string_for_a_bool_and_converts_numbers():
    from peopleflow.algorithms.tracker import TrackerParams

    with pytest.raises(ValueError, match=r'TrackerParams\.regroup: expected true or false, got "false"'):
        from_dict(TrackerParams, {"regroup": "false"})
    with pytest.raises(ValueError, match=r"TrackerParams\.confirm_hits: expected an integer, got 2\.5"):
        from_dict(TrackerParams, {"confirm_hits": 2.5})
    p = from_dict(TrackerParams, {"gate_m": 1, "confirm_hits": 4.0, "of_another_class": 1})
    assert p.gate_m == 1.0 and isinstance(p.gate_m, float) and p.confirm_hits == 4 and isinstance(p.confirm_hits, int)


def test_the_schema_resolves_and_a_table_s_classes_agree_on_shared_keys():
    tables = [*SCHEMA.items(), *((f"{n}.{k}", sub) for n, t in SCHEMA.items()
                                 for k, sub in t.keys.items() if isinstance(sub, Table))]
    for name, table in tables:
        keys: dict[str, object] = {}
        for ref in table.classes:
            fields = field_types(_resolve(ref))
            assert fields, f"[{name}]: {ref} has no fields"
            for k, hint in fields.items():
                assert keys.setdefault(k, hint) == hint, f"[{name}] {k}: two classes give it two types"


def test_loading_a_site_without_stage_tables_imports_no_stage_module(tmp_path):
    p = write_site(tmp_path, GOOD)
    code = ("import sys; from peopleflow.config import load_site; load_site(sys.argv[1]); "
            "print(sorted(m for m in ('numba', 'scipy', 'peopleflow.algorithms.tracker') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr


def test_cli_run_stops_on_a_misspelt_key_with_one_line(tmp_path):
    p = write_site(tmp_path, GOOD + "[recorder]\nflush = 2.0\n")
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    r = subprocess.run([PEOPLEFLOW, "run", str(p), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60, env=env)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert str(p) in lines[0] and "[recorder] unknown key 'flush' (did you mean 'flush_s'?)" in lines[0]
    assert not (tmp_path / "out").exists()
