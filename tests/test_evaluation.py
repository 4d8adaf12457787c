"""Scoring: CLEAR-MOT counts, ID switches, detection AP, event F1, the eval command."""

from __future__ import annotations

from pathlib import Path

import pytest

from peopleflow import evaluation as ev
from peopleflow.cli import main as cli


def frames(rows):
    out = {}
    for t, i, x, y, *st in rows:
        out.setdefault(float(t), []).append(ev.Obj(i, x, y, st[0] if st else ""))
    return out


def test_perfect_tracks_score_one():
    truth = frames([(t, 1, 0.1 * t, 0.0, "walk") for t in range(10)])
    hyp = frames([(t, 7, 0.1 * t + 0.05, 0.0, "walk") for t in range(10)])
    m = ev.clear_mot(truth, hyp, 0.5)
    assert m.mota == 1.0 and m.id_switches == 0 and m.misses == 0 and m.false_positives == 0
    assert m.motp == pytest.approx(0.05)
    assert m.state_accuracy == 1.0


def test_id_switch_misses_and_false_positives():
    truth = frames([(t, 1, 0.0, 0.0) for t in range(10)])
    hyp = frames([(t, 5 if t < 5 else 6, 0.0, 0.0) for t in range(10)] + [(3, 9, 4.0, 4.0)])
    m = ev.clear_mot(truth, hyp, 0.5)
    assert m.id_switches == 1 and m.false_positives == 1 and m.misses == 0
    assert m.mota == pytest.approx(1 - 2 / 10)
    far = frames([(t, 5, 0.0, 0.8) for t in range(10)])
    m = ev.clear_mot(truth, far, 0.5)
    assert m.misses == 10 and m.false_positives == 10 and m.mota == -1.0


def test_dont_care_truth_is_neither_miss_nor_false_positive():
    truth = frames([(t, 1, 0.0, 0.0) for t in range(4)])
    for objs in truth.values():
        objs[0].care = False
    m = ev.clear_mot(truth, frames([(0, 3, 0.0, 0.0)]), 0.5)
    assert m.gt == 0 and m.misses == 0 and m.false_positives == 0


def test_frames_join_by_time_within_tolerance():
    truth = frames([(1000, 1, 0.0, 0.0), (1040, 1, 0.0, 0.0)])
    hyp = frames([(1000.4, 2, 0.0, 0.0), (1040.2, 2, 0.0, 0.0)])
    assert ev.clear_mot(truth, hyp, 0.5, time_tol_ms=1.0).mota == 1.0


def test_detection_ap_ranks_by_score():
    truth = frames([(0, 1, 0.0, 0.0), (0, 2, 2.0, 0.0)])
    dets = {0.0: [ev.Obj(-1, 0.0, 0.0, "", 0.9), ev.Obj(-1, 5.0, 5.0, "", 0.8), ev.Obj(-1, 2.0, 0.1, "", 0.3)]}
    r = ev.detection_ap(truth, dets, 0.5)
    assert r.recall == 1.0 and r.precision == pytest.approx(2 / 3)
    assert r.ap == pytest.approx(0.5 * 1.0 + 0.5 * (2 / 3))


def test_event_f1_with_time_tolerance_and_portal():
    t = [ev.EventRec(1000, 1, "enter", 0, 0, "west"), ev.EventRec(5000, 1, "exit", 0, 0, "east")]
    h = [ev.EventRec(2500, 4, "enter", 0, 0, "west"), ev.EventRec(5100, 4, "exit", 0, 0, "west")]
    r = ev.event_scores(t, h, time_tol_ms=2000)
    assert r.per_event["enter"] == (1, 0, 0)
    assert r.per_event["exit"] == (0, 1, 1)  # wrong portal
    assert r.f1(("enter", "exit")) == pytest.approx(0.5)


def test_eval_command(tmp_path: Path, capsys):
    head = "t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state\n"
    (tmp_path / "truth.csv").write_text(head + "".join(f"{t},1,{t / 100},0,1,0,0,walk\n" for t in range(0, 400, 40)))
    (tmp_path / "tracks.csv").write_text(head + "".join(f"{t},3,{t / 100},0.1,1,0,0,walk\n" for t in range(0, 400, 40))
                                         + "400,3,abc,0,0,0,0,walk\n")
    ev_head = "t_ms,track_id,event,x_m,y_m,angle_rad,portal\n"
    (tmp_path / "te.csv").write_text(ev_head + "0,1,enter,0,0,0,west\n0,1,walk,0,0,0,\n")
    (tmp_path / "he.csv").write_text(ev_head + "120,3,enter,0,0,0,west\n")
    rc = cli(["eval", "--tracks", str(tmp_path / "tracks.csv"), "--truth", str(tmp_path / "truth.csv"),
              "--events", str(tmp_path / "he.csv"), "--truth-events", str(tmp_path / "te.csv"),
              "--detections", str(tmp_path / "truth.csv")])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "MOTA 1.0000" in out and "enter/exit F1 1.0000" in out and "walk/stop F1 0.0000" in out
    assert f"{tmp_path / 'tracks.csv'}:12: x_m: not a number" in err  # bad line named, the rest scored
    assert cli(["eval", "--tracks", str(tmp_path / "nope.csv"), "--truth", str(tmp_path / "truth.csv")]) == 2


def test_people_no_sensor_saw_are_dont_care(tmp_path):
    """With simulator truth (a beams column) a person out of every sensor's view does not count."""
    truth = tmp_path / "truth.csv"
    rows = ["t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state,beams"]
    for i in range(40):  # person 1 seen all along; person 2 only in the hallway, never hit
        rows.append(f"{i * 100},1,{i * 0.1:.2f},0,1,0,0,walk,12")
        rows.append(f"{i * 100},2,{i * 0.1:.2f},9,1,0,0,walk,0")
    truth.write_text("\n".join(rows) + "\n")
    hyp = tmp_path / "tracks.csv"
    hyp.write_text("t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state\n"
                   + "".join(f"{i * 100},7,{i * 0.1:.2f},0.05,1,0,0,walk\n" for i in range(40)))
    t = ev.read_tracks(truth)
    h = ev.read_tracks(hyp)
    assert ev.clear_mot(t, h).mota == pytest.approx(0.5)
    assert ev.mark_visible(t) == 40
    assert ev.clear_mot(t, h).mota == pytest.approx(1.0)


def test_bad_beams_value_is_reported_with_file_and_line(tmp_path):
    truth = tmp_path / "truth.csv"
    truth.write_text("t_ms,track_id,x_m,y_m,vx_mps,vy_mps,heading_rad,state,beams\n"
                     "0,1,0.0,0,1,0,0,walk,12\n"
                     "100,1,0.1,0,1,0,0,walk,lots\n"
                     "200,1,0.2,0,1,0,0,walk,\n")
    lines: list[str] = []
    t = ev.read_tracks(truth, report=lines.append)
    assert lines == [f"{truth}:3: beams: not a number: 'lots'"]
    assert [o.beams for _, objs in sorted(t.items()) for o in objs] == [12, None, None], \
        "the row is kept (its position is good), its beams unknown"


def test_target_csv_is_scored_on_the_person_off_them_and_by_its_switches(tmp_path):
    """target.csv (range, bearing) against where the person is: on within 0.5 m, on someone
    else, not held; a change of track id while the person is in view is a switch; a bad
    line is reported with file and line and the rest is read."""
    p = tmp_path / "target.csv"
    p.write_text("t_ms,track_id,range_m,bearing_rad\n"
                 "0,4,2.0,0.0\n"
                 "100,4,2.0,0.1\n"
                 "200,7,3.0,0.0\n"
                 "300,7,oops,0.0\n")
    lines = []
    target = ev.read_target(p, report=lines.append)
    assert lines == [f"{p}:5: range_m: not a number: 'oops'"]
    assert target[100][0].id == 4 and target[100][0].y == pytest.approx(2.0 * 0.0998334, abs=1e-6)
    person = {t: [ev.Obj(1, 2.0, 0.0)] for t in (0.0, 100.0, 200.0, 300.0)}
    others = {200.0: [ev.Obj(2, 3.1, 0.0)]}
    s = ev.score_target(person, target, 0.5, others)
    # 0: on; 100: 0.2 m off, on; 200: on someone else, and a switch 4 -> 7; 300: not held
    assert (s.labelled, s.held, s.on, s.wrong, s.switches) == (4, 3, 2, 1, 1)
    person[0.0][0].care = False  # not in view: not counted
    assert ev.score_target(person, target, 0.5, others).labelled == 3
