"""Every mistake a user can make ends in one clear line, never a hang, a crash loop or a
silent wrong answer. Each test runs the real command as a user would and gives it 20 s."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from busutil import PEOPLEFLOW, free_port, isolated_env, memory_site, unique_site_name
from conftest import shared_data_path
from peopleflow import messages
from peopleflow.bus import Bus
from peopleflow.errors import print_bug
from peopleflow.sim import presets
from peopleflow.sim.writer import write_scenario
from peopleflow.supervisor import AT_START_S, MAX_FAILURES_PER_HOUR, Child, RunOptions, Supervisor

LIMIT_S = 20.0


def peopleflow(*args: str, cwd: Path | None = None, timeout: float = LIMIT_S) -> subprocess.CompletedProcess:
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    return subprocess.run([PEOPLEFLOW, *args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def one_line(r: subprocess.CompletedProcess, *words: str) -> str:
    """Exit 2 and exactly one line on stderr that holds each of `words`."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{r.stderr[-2000:]}"
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"
    return lines[0]


def renamed(site: Path, name: str) -> Path:
    """Each test's own site name, so its bus keys are its own."""
    site.write_text(site.read_text().replace('name = "hall"', f'name = "{name}"'))
    return site


@pytest.fixture(scope="module")
def hall(tmp_path_factory) -> Path:
    """20 s of the simulated hall, without the Hokuyo's pose (as `simulate` writes it)."""
    return write_scenario(presets.get("hall"), 20.0, tmp_path_factory.mktemp("hall"), seed=2)


@pytest.fixture
def posed_hall(hall, tmp_path) -> Path:
    """A copy of the hall with every pose given: ready to run."""
    folder = tmp_path / "site"
    shutil.copytree(hall.parent, folder)
    site = folder / "site.toml"
    truth = __import__("json").loads((folder / "truth" / "calibration.json").read_text())["sensors"]["hokuyo"]
    text = site.read_text().replace(
        'source = "file:logs/hokuyo.txt"',
        f'source = "file:logs/hokuyo.txt"\npose = {{ x = {truth["x"]}, y = {truth["y"]}, yaw = {truth["yaw"]} }}')
    site.write_text(text)
    return renamed(site, unique_site_name("m"))


@pytest.fixture
def read_only_dir(tmp_path) -> Path:
    """A read-only file system (a tmpfs mounted ro): root may write anywhere else."""
    mnt = tmp_path / "ro"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here ({r.stderr.decode().strip()}); needs root")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


# --- the site and its sources --------------------------------------------------------


def test_a_sensor_without_pose_or_calibration_is_refused(hall, tmp_path):
    """Straight after `simulate`: the Hokuyo has no pose; running would put it at the origin."""
    line = one_line(peopleflow("run", str(hall), "--out", str(tmp_path / "out"), "--fast"),
                    "'hokuyo'", "no pose", "peopleflow calibrate")
    assert str(hall) in line
    assert not (tmp_path / "out" / "capture.mcap").exists(), "nothing started"


def test_a_calibration_written_elsewhere_is_said_and_not_used(hall, tmp_path):
    site_dir = tmp_path / "site"
    shutil.copytree(hall.parent, site_dir)
    site = renamed(site_dir / "site.toml", unique_site_name("m"))
    r = peopleflow("calibrate", str(site), "--out", "elsewhere.json", cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "elsewhere.json").exists(), "a relative --out is relative to the current folder"
    assert "reads its calibration from" in r.stderr and "elsewhere.json" in r.stderr
    one_line(peopleflow("run", str(site), "--out", str(tmp_path / "out"), "--fast"), "'hokuyo'", "no pose")


def test_an_empty_reference_log_is_refused(posed_hall, tmp_path):
    (posed_hall.parent / "logs" / "sick.csv").write_text("")
    one_line(peopleflow("run", str(posed_hall), "--out", str(tmp_path / "out"), "--fast"),
             "'sick'", "logs/sick.csv", "no scans")


def test_a_log_of_nothing_but_bad_lines_is_refused(posed_hall, tmp_path):
    (posed_hall.parent / "logs" / "hokuyo.txt").write_text("not a scan\nnor this\n")
    one_line(peopleflow("run", str(posed_hall), "--out", str(tmp_path / "out"), "--fast"),
             "'hokuyo'", "no scans")


def test_a_missing_log_is_refused(posed_hall, tmp_path):
    (posed_hall.parent / "logs" / "hokuyo.txt").unlink()
    one_line(peopleflow("run", str(posed_hall), "--out", str(tmp_path / "out")), "hokuyo.txt", "not found")


def bag_site(tmp_path: Path, topic: str | None) -> Path:
    bag = shared_data_path() / "leg_tracker" / "demo_stationary_simple_environment.bag"
    site = tmp_path / "site.toml"
    topic_line = f'topic = "{topic}"\n' if topic else ""
    site.write_text(f'[site]\nname = "{unique_site_name("b")}"\n[[sensor]]\nid = "front"\nmodel = "laserscan"\n'
                    f'source = "rosbag:{bag}"\n{topic_line}')
    return site


@pytest.mark.realdata
def test_a_bag_topic_that_is_not_there_is_refused(tmp_path):
    line = one_line(peopleflow("run", str(bag_site(tmp_path, "/scann")), "--out", str(tmp_path / "out"), "--fast"),
                    "'front'", "/scann")
    assert "/scan" in line.replace("/scann", ""), "the topics that are there are named"


@pytest.mark.realdata
def test_a_bag_with_one_laserscan_topic_needs_no_topic(tmp_path):
    from peopleflow.config import load_site

    assert load_site(bag_site(tmp_path, None)).sensors[0].topic == "/scan"


# --- outputs ---------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["run", "simulate", "export"])
def test_out_naming_a_file_is_refused(command, posed_hall, tmp_path):
    a_file = tmp_path / "taken"
    a_file.write_text("mine\n")
    first = {"run": str(posed_hall), "simulate": "hall", "export": str(_a_capture(tmp_path))}[command]
    one_line(peopleflow(command, first, "--out", str(a_file)), "--out", str(a_file), "not a folder")
    assert a_file.read_text() == "mine\n", "the user's file is untouched"


def _a_capture(tmp_path: Path) -> Path:
    """A tiny valid capture for `export` to read (the project's own writer)."""
    from peopleflow.io.mcap_writer import CaptureWriter

    folder = tmp_path / "cap"
    with contextlib.closing(CaptureWriter(folder)) as w:
        w.write("pf/x/status/a", messages.encode(messages.make("status", "a", 0, 1, service="a", state="running",
                                                             message="", counters={})), 1, 1, None)
    return folder


def test_calibrate_out_naming_a_folder_is_refused_before_the_work(hall, tmp_path):
    t = time.monotonic()
    one_line(peopleflow("calibrate", str(hall), "--out", str(tmp_path)), "--out", "is a folder")
    assert time.monotonic() - t < 10, "refused at once, not after calibrating"


@pytest.mark.parametrize("command", ["run", "simulate", "export", "calibrate", "demo"])
def test_a_read_only_output_is_refused_before_the_work(command, posed_hall, hall, read_only_dir, tmp_path):
    out = read_only_dir / "out"
    args = {
        "run": ["run", str(posed_hall), "--out", str(out), "--fast"],
        "simulate": ["simulate", "hall", "--out", str(out)],
        "export": ["export", str(_a_capture(tmp_path)), "--out", str(out)],
        "calibrate": ["calibrate", str(hall), "--out", str(read_only_dir / "calibration.json")],
        "demo": ["demo", "--out", str(out)],
    }[command]
    one_line(peopleflow(*args), str(read_only_dir), "Read-only file system")


# --- the run itself ----------------------------------------------------------------------


def test_speed_zero_is_as_fast_as_possible(posed_hall, tmp_path):
    """At 1x a 20 s log with --duration 10 would be cut at 10 s; as fast as possible it is
    replayed whole, and the run ends by itself."""
    r = peopleflow("run", str(posed_hall), "--out", str(tmp_path / "out"), "--speed", "0", timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    ref_lines = sum(1 for line in (posed_hall.parent / "logs" / "sick.csv").open() if line.strip())
    assert f"scans={ref_lines}," in r.stderr, r.stderr[-2000:]


def test_a_stage_that_fails_the_same_way_at_start_twice_ends_the_run(posed_hall, tmp_path, monkeypatch):
    """A stage that can never start (here: an argument it does not know) is given up on the
    second identical failure, and a replay ends non-zero with the reason instead of looping."""
    from peopleflow.config import load_site

    monkeypatch.setenv("PEOPLEFLOW_BUS", f"tcp/127.0.0.1:{free_port()}")
    sup = Supervisor(load_site(posed_hall), RunOptions(tmp_path / "out", fast=True,
                                                         extra_args={"events": ["--no-such-option"]}))
    t = time.monotonic()
    rc = asyncio.run(asyncio.wait_for(sup.run(), LIMIT_S))
    assert time.monotonic() - t < LIMIT_S
    assert rc == 1
    events = sup.children["events"]
    assert events.given_up and "failed twice at start" in events.given_up
    assert events.restarts == 1
    summary = "\n".join(sup.summary())
    assert "given up" in summary and "stopped" in summary
    assert "exit -15" not in summary and "exit=-15" not in summary


def test_live_restart_budget_is_per_hour_of_running(monkeypatch):
    """Live, a service survives any number of crashes spread over time; only more than
    MAX_FAILURES_PER_HOUR within one hour gives it up."""
    sup = Supervisor(memory_site(), RunOptions(Path("/nonexistent")))
    clock = [1_000_000.0]
    monkeypatch.setattr("peopleflow.supervisor.time.time", lambda: clock[0])

    class Gone:
        pid = -1

    child = Child("fusion", ["x"])
    sup.children[child.name] = child
    for _ in range(3 * MAX_FAILURES_PER_HOUR):  # a crash every 20 minutes, for a day
        child.proc, child.started_at = Gone(), clock[0]
        clock[0] += 1200.0
        sup._failed(child, 1, finite=False)
    assert not child.given_up and not sup.fatal, "spread-out crashes are survived"
    assert child.restarts == 3 * MAX_FAILURES_PER_HOUR
    for _ in range(MAX_FAILURES_PER_HOUR + 1):  # then a burst
        child.proc, child.started_at = Gone(), clock[0]
        clock[0] += 2 * AT_START_S
        sup._failed(child, 1, finite=False)
    assert child.given_up and "within an hour" in child.given_up
    assert not sup.fatal, "live, the rest of the graph keeps running"


def test_a_recorder_that_runs_out_of_space_pauses_and_the_run_goes_on(posed_hall, tmp_path):
    """The disk fills during the run: the recorder says so in one line and stops writing, the
    graph goes on (nothing waits on the recorder, even under --fast), and the run ends cleanly
    with a summary that says how much was not recorded. (Space that returns is tests/test_disk_full.py.)"""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.decode().strip()}); needs root")
    try:
        r = peopleflow("run", str(posed_hall), "--out", str(mnt / "out"), "--fast", timeout=60)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("No space left on device") >= 1
    assert r.stderr.count("recording paused") == 1
    assert "messages not recorded" in r.stderr and "not_recorded=" in r.stderr
    assert "giving up" not in r.stderr
    assert "Traceback" not in r.stderr


# --- bugs: a traceback once, with where to report it -------------------------------------


def test_a_bug_prints_its_traceback_once(tmp_path, capsys):
    seen = tmp_path / "fusion.traceback.txt"
    for _ in range(3):  # three crashes of a restarted service, the same way
        try:
            {}["missing"]
        except KeyError as e:
            print_bug("peopleflow service fusion", e, seen_file=seen)
    err = capsys.readouterr().err
    assert err.count("Traceback") == 1
    assert "please report it" in err
    assert err.count("crashed again the same way") == 2


async def test_a_handler_exception_ends_the_stage_instead_of_counting_bad_input(monkeypatch):
    """A bug in a stage's handler must not be counted as a bad message with its state half
    applied: it ends the service (the supervisor restarts it). A bad payload is still counted."""
    from peopleflow.services.base import OneInputStage, ServiceContext, ServiceOptions

    monkeypatch.setenv("PEOPLEFLOW_BUS", f"tcp/127.0.0.1:{free_port()}")
    site = memory_site()
    async with Bus(site, "stage", listen=True) as bus:
        ctx = ServiceContext(site, "stage", bus, ServiceOptions())
        stage = OneInputStage(ctx, bus.keys.tracks, "tracks", "tracking")
        pub = bus.publisher(bus.keys.tracks)
        handled: list[int] = []

        async def handle(msg) -> None:
            handled.append(msg.seq)
            if msg.seq == 1:
                raise RuntimeError("a bug in the handler")

        def decode(payload: bytes):
            msg = messages.decode(payload)
            return type("M", (), {"seq": msg["seq"]})

        async def feed() -> None:
            await asyncio.sleep(0.3)
            pub.put_bytes(b"\xc1 not msgpack")
            for seq in range(3):
                pub.put(messages.make("tracks", "tracking", seq, seq + 1, frame=seq, tracks=[]))

        feeder = asyncio.ensure_future(feed())
        with pytest.raises(RuntimeError, match="a bug in the handler"):
            await asyncio.wait_for(stage.run(handle, decode), 10)
        await feeder
        assert ctx.counters.get("bad") == 1, "the bad payload is counted"
        assert handled == [0, 1], "nothing is handled after the bug"


def test_piped_run_is_quiet_and_terminal_run_shows_progress(posed_hall, tmp_path):
    """Piped: no progress or event lines (they are in events.csv). On a terminal: both."""
    piped = peopleflow("run", str(posed_hall), "--out", str(tmp_path / "piped"), "--fast", timeout=120)
    assert piped.returncode == 0, piped.stderr[-2000:]
    assert "progress:" not in piped.stderr and "  event " not in piped.stderr
    import pty

    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    main, sub = pty.openpty()
    proc = subprocess.Popen([PEOPLEFLOW, "run", str(posed_hall), "--out", str(tmp_path / "tty"), "--speed", "4"],
                            env=env, stdin=subprocess.DEVNULL, stdout=sub, stderr=sub)
    os.close(sub)
    seen = b""
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            try:
                chunk = os.read(main, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            seen += chunk
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(main)
    text = seen.decode(errors="replace")
    assert proc.returncode == 0, text[-2000:]
    assert "service up: fusion" in text
    assert "progress:" in text and "people now=" in text
    assert "  event " in text, "events are shown as they happen"


def test_two_runs_in_a_row_on_one_endpoint(posed_hall, tmp_path):
    """A run straight after another on the same endpoint (cron, a restart after a crash): the
    first run's connections in TIME_WAIT do not count as a user of the port."""
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    for k in range(2):
        r = subprocess.run([PEOPLEFLOW, "run", str(posed_hall), "--out", str(tmp_path / f"out{k}"), "--fast"],
                           env=env, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
        assert r.returncode == 0, f"run {k + 1}: {r.stderr[-2000:]}"
    a, b = ((tmp_path / f"out{k}" / "tracks.csv").read_bytes() for k in range(2))
    assert a == b


@pytest.mark.realdata
def test_output_into_a_closed_pipe_ends_quietly(shared_data):
    """`peopleflow inspect ... | head`: the reader goes away; no traceback, exit 141 like a shell tool."""
    bags = sorted(str(p) for p in (shared_data / "leg_tracker").glob("*.bag"))
    proc = subprocess.Popen([PEOPLEFLOW, "inspect", *bags], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # gone before the first write, as `head` is after its lines
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "Broken pipe" not in err, err
