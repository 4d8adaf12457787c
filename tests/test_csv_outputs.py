"""CSV outputs against the contract's headers (interfaces.md section 4), and `peopleflow export`."""

from __future__ import annotations

import csv
import subprocess

import pytest

from busutil import PEOPLEFLOW
from peopleflow import messages
from peopleflow.bus import Keys
from peopleflow.io.csv_outputs import CsvOutputs, t_ms
from peopleflow.io.mcap_writer import CaptureWriter, bus_channel

T = 1_375_192_800_041_000_000  # 2013-07-30T14:00:00.041Z


def read(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def tracks_msg(seq, stamp, tracks):
    return messages.make("tracks", "tracking", seq, stamp, frame=seq, tracks=tracks)


def track(i, x, y, state="walk", **extra):
    return {"id": i, "x": x, "y": y, "vx": 0.5, "vy": -0.25, "heading": -0.4636476, "state": state, **extra}


def event_msg(seq, stamp, tid, event, portal=""):
    return messages.make("event", "events", seq, stamp, track_id=tid, event=event, x=1.25, y=-2.5, angle=3.14159265,
                         portal=portal)


def detections_msg(seq, stamp, dets):
    return messages.make("detections", "fusion", seq, stamp, frame=seq, detections=dets)


@pytest.mark.parametrize("ns, text", [
    (1_375_192_800_041_000_000, "1375192800041"),
    (1_375_192_800_041_500_000, "1375192800041.5"),
    (1_375_192_800_041_000_001, "1375192800041.000001"),
    (1_500_000, "1.5"), (0, "0"), (-1_500_000, "-1.5"),
])
def test_t_ms_has_fractional_milliseconds_only_where_the_stamp_has_them(ns, text):
    assert t_ms(ns) == text


def test_headers_and_rows_follow_the_contract(tmp_path):
    with CsvOutputs(tmp_path) as out:
        assert out.write(tracks_msg(0, T, [track(1, 1.0, 2.0), track(2, -3.5, 0.123456, "stop")])) == 2
        assert out.write(tracks_msg(1, T + 20_500_000, [])) == 0
        out.write(event_msg(0, T, 1, "enter", "west"))
        out.write(event_msg(1, T + 1_000_000, 1, "walk"))
        out.write(detections_msg(0, T, [{"x": 1.0, "y": 2.0, "score": 0.875}, {"x": 0.1, "y": 0.2, "score": 1}]))
        assert out.write(messages.make("status", "x", 0, T, service="x", state="running")) == 0  # other kinds: ignored
    assert read(tmp_path / "tracks.csv") == [
        ["t_ms", "track_id", "x_m", "y_m", "vx_mps", "vy_mps", "heading_rad", "state"],
        ["1375192800041", "1", "1.0000", "2.0000", "0.5000", "-0.2500", "-0.4636", "walk"],
        ["1375192800041", "2", "-3.5000", "0.1235", "0.5000", "-0.2500", "-0.4636", "stop"],
    ]
    assert read(tmp_path / "events.csv") == [
        ["t_ms", "track_id", "event", "x_m", "y_m", "angle_rad", "portal"],
        ["1375192800041", "1", "enter", "1.2500", "-2.5000", "3.1416", "west"],
        ["1375192800042", "1", "walk", "1.2500", "-2.5000", "3.1416", ""],
    ]
    assert read(tmp_path / "detections.csv") == [
        ["t_ms", "x_m", "y_m", "score"],
        ["1375192800041", "1.0000", "2.0000", "0.8750"],
        ["1375192800041", "0.1000", "0.2000", "1.0000"],
    ]


def test_files_exist_with_headers_even_without_people(tmp_path):
    CsvOutputs(tmp_path).close()
    for name in ("tracks.csv", "events.csv", "detections.csv"):
        assert len(read(tmp_path / name)) == 1


def test_mobile_reference_adds_sensor_frame_columns(tmp_path):
    with CsvOutputs(tmp_path, mobile=True) as out:
        out.write(tracks_msg(0, T, [track(4, 1.0, 2.0, sx=0.5, sy=-0.25), track(5, 1.0, 2.0)]))
        out.write(detections_msg(0, T, [{"x": 1.0, "y": 2.0, "score": 0.5, "sx": 3.0, "sy": 4.0}]))
        out.write(event_msg(0, T, 4, "stop"))
    tracks = read(tmp_path / "tracks.csv")
    assert tracks[0][-2:] == ["sx_m", "sy_m"]
    assert tracks[1][-2:] == ["0.5000", "-0.2500"]
    assert tracks[2][-2:] == ["", ""]  # not carried by the message: empty, not invented
    dets = read(tmp_path / "detections.csv")
    assert dets[0] == ["t_ms", "x_m", "y_m", "score", "sx_m", "sy_m"]
    assert dets[1] == ["1375192800041", "1.0000", "2.0000", "0.5000", "3.0000", "4.0000"]
    assert read(tmp_path / "events.csv")[0] == ["t_ms", "track_id", "event", "x_m", "y_m", "angle_rad", "portal"]


def test_a_bad_message_writes_no_row_and_the_rest_goes_on(tmp_path):
    with CsvOutputs(tmp_path) as out:
        broken = tracks_msg(0, T, [track(1, 1.0, 2.0), {"id": 2, "x": 1.0}])  # second track lacks fields
        with pytest.raises(KeyError):
            out.write(broken)
        out.write(tracks_msg(1, T, [track(3, 1.0, 2.0)]))
    rows = read(tmp_path / "tracks.csv")
    assert [r[1] for r in rows[1:]] == ["3"]


def test_append_continues_a_file_with_the_same_header(tmp_path):
    with CsvOutputs(tmp_path) as out:
        out.write(tracks_msg(0, T, [track(1, 1.0, 2.0)]))
    with CsvOutputs(tmp_path, append=True) as out:
        out.write(tracks_msg(1, T + 20_000_000, [track(1, 1.1, 2.0)]))
    rows = read(tmp_path / "tracks.csv")
    assert [r[0] for r in rows] == ["t_ms", "1375192800041", "1375192800061"]
    with CsvOutputs(tmp_path, append=False) as out:
        pass
    assert len(read(tmp_path / "tracks.csv")) == 1


def test_export_rewrites_the_csvs_from_a_capture(tmp_path):
    keys = Keys("hall")
    msgs = [
        (keys.detections, detections_msg(0, T, [{"x": 1.0, "y": 2.0, "score": 0.9}])),
        (keys.tracks, tracks_msg(0, T, [track(1, 1.0, 2.0)])),
        (keys.events("enter"), event_msg(0, T, 1, "enter", "west")),
        (keys.tracks, tracks_msg(1, T + 20_250_000, [track(1, 1.01, 2.0), track(2, 5.0, 5.0, "stop")])),
        (keys.events("exit"), event_msg(1, T + 20_250_000, 1, "exit", "east")),
    ]
    live = tmp_path / "live"
    cap = tmp_path / "cap"
    with CaptureWriter(cap, rotate_s=0.5) as w, CsvOutputs(live) as out:  # rotation: export reads the folder
        for i, (key, msg) in enumerate(msgs):
            w.write(key, messages.encode(msg), 1_800_000_000_000_000_000 + i * 400_000_000, msg["stamp_ns"],
                    bus_channel(key, msg["kind"]))
            out.write(msg)
        w.write(keys.tracks, b"\xc1 not msgpack", 1_800_000_000_000_000_000 + 9 * 400_000_000)  # skipped, reported
    assert len(list(cap.glob("*.mcap"))) > 1
    res = subprocess.run([PEOPLEFLOW, "export", str(cap), "--out", str(tmp_path / "exported")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "does not decode" in res.stderr
    for name in ("tracks.csv", "events.csv", "detections.csv"):
        assert (tmp_path / "exported" / name).read_text() == (live / name).read_text(), name
    assert len(read(tmp_path / "exported" / "tracks.csv")) == 4


def test_export_of_a_missing_capture_is_one_line_and_status_2(tmp_path):
    res = subprocess.run([PEOPLEFLOW, "export", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "nope.mcap" in res.stderr


def test_odd_numbers_and_texts_are_written_as_a_csv_reader_expects(tmp_path):
    """Rows are formatted whole; what one format cannot write is written value by value:
    NaN and inf as empty fields, a tiny negative as 0.0000 (never -0.0000); texts with a
    comma or quote are quoted as the csv module quotes them."""
    with CsvOutputs(tmp_path) as out:
        out.write(tracks_msg(0, T, [track(1, float("nan"), -0.00001, vx=float("inf")), track(2, 1.0, 2.0)]))
        out.write(messages.make("event", "events", 0, T, track_id=2, event="enter", x=-0.00004, y=1.0, angle=0.5,
                                portal='gate "A", north'))
        out.write(detections_msg(0, T, [{"x": 0.5, "y": -0.0, "score": 0.75}]))
    tracks = read(tmp_path / "tracks.csv")
    assert tracks[1] == ["1375192800041", "1", "", "0.0000", "", "-0.2500", "-0.4636", "walk"]
    assert tracks[2] == ["1375192800041", "2", "1.0000", "2.0000", "0.5000", "-0.2500", "-0.4636", "walk"]
    assert read(tmp_path / "events.csv")[1] == ["1375192800041", "2", "enter", "0.0000", "1.0000", "0.5000",
                                                'gate "A", north']
    assert read(tmp_path / "detections.csv")[1] == ["1375192800041", "0.5000", "0.0000", "0.7500"]


def test_append_cuts_back_to_a_checkpoint_and_to_a_whole_line(tmp_path):
    """A restarted recorder: rows written after its last checkpoint come again, so the file is cut
    back to the length the checkpoint saved; a row a kill cut in the middle goes too."""
    with CsvOutputs(tmp_path) as out:
        out.write(tracks_msg(0, T, [track(1, 1.0, 2.0)]))
        lengths = out.lengths()
        out.write(tracks_msg(1, T + 20_000_000, [track(1, 1.1, 2.0)]))  # after the checkpoint
    assert len(read(tmp_path / "tracks.csv")) == 3
    with CsvOutputs(tmp_path, append=True, lengths=lengths) as out:
        assert (tmp_path / "tracks.csv").stat().st_size == lengths["tracks"]
        out.write(tracks_msg(1, T + 20_000_000, [track(1, 1.1, 2.0)]))  # re-delivered, written once
    assert [r[0] for r in read(tmp_path / "tracks.csv")] == ["t_ms", "1375192800041", "1375192800061"]
    with open(tmp_path / "events.csv", "a") as fh:
        fh.write("1375192800041,7,ent")  # a kill in the middle of a row, no checkpoint to go by
    with CsvOutputs(tmp_path, append=True) as out:
        out.write(event_msg(0, T, 7, "enter", "west"))
    assert read(tmp_path / "events.csv")[1:] == [["1375192800041", "7", "enter", "1.2500", "-2.5000", "3.1416", "west"]]
    with CsvOutputs(tmp_path, append=True, lengths={"detections": 0}):  # never into the header
        pass
    assert read(tmp_path / "detections.csv") == [["t_ms", "x_m", "y_m", "score"]]
