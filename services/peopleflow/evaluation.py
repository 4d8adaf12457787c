"""Scoring a run against ground truth: CLEAR-MOT, detection AP, event F1, state accuracy.

Inputs are the contract's CSV files (tracks.csv / events.csv / detections.csv and the
same formats for the truth, as `peopleflow simulate` writes them) or the same rows in
memory. Frames are matched by time: a hypothesis frame joins the truth frame nearest in
time within `time_tol_ms` (the simulator labels truth with the reference scans' own
stamps, so they match exactly); a frame present on one side only is a frame with nobody
on the other (all its objects are misses, resp. false positives).

CLEAR-MOT (Bernardin & Stiefelhagen 2008): per frame, correspondences of the previous
frame are kept while within the threshold, the rest are assigned by the Hungarian
algorithm on the distance with a gate at the threshold; an ID switch is a truth object
matched to a different hypothesis than the last time it was matched.
MOTA = 1 - (misses + false positives + ID switches) / truth objects; MOTP = mean
distance of the matches.
"""

from __future__ import annotations

import csv
import math
import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass
class Obj:
    id: int
    x: float
    y: float
    state: str = ""
    score: float = 1.0
    care: bool = True  # truth only: False = "don't care" (e.g. out of every sensor's view)
    beams: int | None = None  # truth only: returns the sensors got on this person (simulator truth)


Frames = dict[float, list[Obj]]


@dataclass
class EventRec:
    t_ms: float
    track_id: int
    event: str
    x: float
    y: float
    portal: str = ""


@dataclass
class MotResult:
    frames: int = 0
    gt: int = 0
    matches: int = 0
    misses: int = 0
    false_positives: int = 0
    id_switches: int = 0
    dist_sum: float = 0.0
    state_agree: int = 0
    state_total: int = 0
    truth_ids: int = 0
    hyp_ids: int = 0
    mostly_tracked: int = 0
    fragments: int = 0

    @property
    def mota(self) -> float:
        return 1.0 - (self.misses + self.false_positives + self.id_switches) / self.gt if self.gt else float("nan")

    @property
    def motp(self) -> float:
        return self.dist_sum / self.matches if self.matches else float("nan")

    @property
    def state_accuracy(self) -> float:
        return self.state_agree / self.state_total if self.state_total else float("nan")


@dataclass
class DetResult:
    precision: float
    recall: float
    ap: float
    detections: int
    gt: int


@dataclass
class EventResult:
    per_event: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # tp, fp, fn

    def f1(self, events: Iterable[str]) -> float:
        tp = sum(self.per_event.get(e, (0, 0, 0))[0] for e in events)
        fp = sum(self.per_event.get(e, (0, 0, 0))[1] for e in events)
        fn = sum(self.per_event.get(e, (0, 0, 0))[2] for e in events)
        return 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else float("nan")


# --- reading ---

def _rows(path: str | Path, need: tuple[str, ...], report=None) -> Iterable[tuple[int, dict[str, str]]]:
    report = report or (lambda line: print(line, file=sys.stderr))
    p = Path(path)
    with open(p, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return
        header = [h.strip() for h in header]
        missing = [c for c in need if c not in header]
        if missing:
            raise ValueError(f"{p}:1: missing column(s) {', '.join(missing)}")
        for i, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < len(header):
                report(f"{p}:{i}: expected {len(header)} fields, got {len(row)}")
                continue
            yield i, dict(zip(header, row, strict=False))


def _num(p: Path | str, i: int, d: dict[str, str], k: str, report) -> float | None:
    try:
        v = float(d[k])
    except ValueError:
        report(f"{p}:{i}: {k}: not a number: {d[k]!r}")
        return None
    if not math.isfinite(v):
        report(f"{p}:{i}: {k}: not finite")
        return None
    return v


def read_tracks(path: str | Path, report=None) -> Frames:
    """tracks.csv -> {t_ms: [Obj]} (bad lines reported with file and line, and skipped)."""
    report = report or (lambda line: print(line, file=sys.stderr))
    frames: Frames = defaultdict(list)
    for i, d in _rows(path, ("t_ms", "track_id", "x_m", "y_m"), report):
        vals = [_num(path, i, d, k, report) for k in ("t_ms", "track_id", "x_m", "y_m")]
        if any(v is None for v in vals):
            continue
        t, tid, x, y = vals
        beams = _num(path, i, d, "beams", report) if d.get("beams", "").strip() else None
        frames[t].append(Obj(int(tid), x, y, d.get("state", "").strip(),
                             beams=None if beams is None else int(beams)))
    return dict(frames)


def mark_visible(truth: Frames, window_ms: float = 500.0, min_beams: int = 3) -> int:
    """Make truth people whom no sensor saw don't-care (MOTA over visible people).

    A truth row counts while the person got `min_beams` returns or more in some frame
    within `window_ms` of it (people in hallways out of view, or hidden for long, do not
    count; a short occlusion still does, so coasting is scored). Needs truth with a
    `beams` column (the simulator's); returns how many rows became don't-care.
    """
    seen: dict[int, list[float]] = defaultdict(list)
    for t, objs in truth.items():
        for o in objs:
            if o.beams is not None and o.beams >= min_beams:
                seen[o.id].append(t)
    times = {k: np.sort(np.array(v)) for k, v in seen.items()}
    dropped = 0
    for t, objs in truth.items():
        for o in objs:
            ts = times.get(o.id)
            i = int(np.searchsorted(ts, t)) if ts is not None else 0
            near = [abs(ts[j] - t) for j in (i - 1, i) if ts is not None and 0 <= j < len(ts)]
            o.care = bool(near) and min(near) <= window_ms
            dropped += not o.care
    return dropped


def read_detections(path: str | Path, report=None) -> Frames:
    report = report or (lambda line: print(line, file=sys.stderr))
    frames: Frames = defaultdict(list)
    for i, d in _rows(path, ("t_ms", "x_m", "y_m"), report):
        vals = [_num(path, i, d, k, report) for k in ("t_ms", "x_m", "y_m")]
        if any(v is None for v in vals):
            continue
        s = _num(path, i, d, "score", report) if "score" in d else 1.0
        frames[vals[0]].append(Obj(-1, vals[1], vals[2], "", 1.0 if s is None else s))
    return dict(frames)


def read_events(path: str | Path, report=None) -> list[EventRec]:
    report = report or (lambda line: print(line, file=sys.stderr))
    out = []
    for i, d in _rows(path, ("t_ms", "track_id", "event"), report):
        t = _num(path, i, d, "t_ms", report)
        tid = _num(path, i, d, "track_id", report)
        if t is None or tid is None:
            continue
        x = float(d.get("x_m") or "nan")
        y = float(d.get("y_m") or "nan")
        out.append(EventRec(t, int(tid), d["event"].strip(), x, y, (d.get("portal") or "").strip()))
    return out


def read_target(path: str | Path, report=None) -> Frames:
    """target.csv (run --follow) -> {t_ms: [Obj(track_id, x, y)]}, the followed person in the
    reference sensor's frame (x, y from range and bearing)."""
    report = report or (lambda line: print(line, file=sys.stderr))
    frames: Frames = {}
    need = ("t_ms", "track_id", "range_m", "bearing_rad")
    for i, d in _rows(path, need, report):
        vals = [_num(path, i, d, k, report) for k in need]
        if any(v is None for v in vals):
            continue
        t, tid, r, b = vals
        frames[t] = [Obj(int(tid), r * math.cos(b), r * math.sin(b))]
    return frames


def frames_from_rows(rows: Iterable) -> Frames:
    """Rows with t_ms, track_id, x, y, state (e.g. the simulator's TrackRow) -> Frames."""
    frames: Frames = defaultdict(list)
    for r in rows:
        frames[float(r.t_ms)].append(Obj(int(r.track_id), float(r.x), float(r.y), str(getattr(r, "state", ""))))
    return dict(frames)


# --- alignment ---

def align(truth: Frames, hyp: Frames, time_tol_ms: float) -> list[tuple[list[Obj], list[Obj]]]:
    """Pairs of (truth objects, hypothesis objects) per frame, in time order."""
    tt = np.array(sorted(truth))
    joined: dict[float, list[Obj]] = {}
    alone = []
    for h in sorted(hyp):
        if len(tt):
            i = int(np.searchsorted(tt, h))
            cand = [j for j in (i - 1, i) if 0 <= j < len(tt)]
            j = min(cand, key=lambda j: abs(tt[j] - h))
            if abs(tt[j] - h) <= time_tol_ms and tt[j] not in joined:
                joined[tt[j]] = hyp[h]
                continue
        alone.append(h)
    out = [(t, truth[t], joined.get(t, [])) for t in tt]
    out += [(h, [], hyp[h]) for h in alone]
    out.sort(key=lambda e: e[0])
    return [(a, b) for _, a, b in out]


# --- CLEAR-MOT ---

def clear_mot(truth: Frames, hyp: Frames, threshold: float = 0.5, time_tol_ms: float = 20.0) -> MotResult:
    res = MotResult()
    last_match: dict[int, int] = {}  # truth id -> hyp id of the last match (ID switches)
    prev: dict[int, int] = {}  # the previous frame's correspondences
    tracked_frames: dict[int, int] = defaultdict(int)
    present_frames: dict[int, int] = defaultdict(int)
    was_tracked: dict[int, bool] = {}
    hyp_ids: set[int] = set()
    for gts, hs in align(truth, hyp, time_tol_ms):
        res.frames += 1
        res.gt += len(gts)
        hyp_ids.update(h.id for h in hs)
        gi = {g.id: k for k, g in enumerate(gts)}
        hi = {h.id: k for k, h in enumerate(hs)}
        pairs: dict[int, int] = {}
        for g_id, h_id in prev.items():
            if g_id in gi and h_id in hi:
                g, h = gts[gi[g_id]], hs[hi[h_id]]
                if math.hypot(g.x - h.x, g.y - h.y) <= threshold:
                    pairs[gi[g_id]] = hi[h_id]
        free_g = [k for k in range(len(gts)) if k not in pairs]
        used_h = set(pairs.values())
        free_h = [k for k in range(len(hs)) if k not in used_h]
        if free_g and free_h:
            G = np.array([[gts[k].x, gts[k].y] for k in free_g])
            H = np.array([[hs[k].x, hs[k].y] for k in free_h])
            d = np.hypot(*(G[:, None, :] - H[None, :, :]).transpose(2, 0, 1))
            c = np.where(d <= threshold, d, 1e6)
            r, cc = linear_sum_assignment(c)
            for a, b in zip(r, cc, strict=True):
                if c[a, b] < 1e6:
                    pairs[free_g[a]] = free_h[b]
        cur: dict[int, int] = {}
        ignored = 0
        for gk, hk in list(pairs.items()):
            g, h = gts[gk], hs[hk]
            if not g.care:  # a hypothesis on a don't-care object is neither a match nor a false positive
                ignored += 1
                del pairs[gk]
                cur[g.id] = h.id
                continue
            cur[g.id] = h.id
            if g.id in last_match and last_match[g.id] != h.id:
                res.id_switches += 1
            last_match[g.id] = h.id
            res.dist_sum += math.hypot(g.x - h.x, g.y - h.y)
            if g.state and h.state:
                res.state_total += 1
                res.state_agree += int(g.state == h.state)
        for g in gts:
            if not g.care:
                continue
            present_frames[g.id] += 1
            tracked = g.id in cur
            tracked_frames[g.id] += int(tracked)
            if was_tracked.get(g.id) and not tracked:
                res.fragments += 1
            was_tracked[g.id] = tracked
        care = sum(1 for g in gts if g.care)
        res.gt -= len(gts) - care
        res.matches += len(pairs)
        res.misses += care - len(pairs)
        res.false_positives += len(hs) - len(pairs) - ignored
        prev = cur
    res.truth_ids = len(present_frames)
    res.hyp_ids = len(hyp_ids)
    res.mostly_tracked = sum(1 for g, n in present_frames.items() if tracked_frames[g] >= 0.8 * n)
    return res


# --- detections ---

def detection_ap(truth: Frames, dets: Frames, threshold: float = 0.5, time_tol_ms: float = 20.0) -> DetResult:
    """Precision / recall / average precision of scored detections (greedy by score per frame)."""
    scored: list[tuple[float, bool]] = []
    n_gt = 0
    for gts, ds in align(truth, dets, time_tol_ms):
        n_gt += len(gts)
        taken = np.zeros(len(gts), dtype=bool)
        G = np.array([[g.x, g.y] for g in gts]).reshape(-1, 2)
        for d in sorted(ds, key=lambda d: -d.score):
            ok = False
            if len(G):
                dist = np.hypot(G[:, 0] - d.x, G[:, 1] - d.y)
                dist[taken] = np.inf
                j = int(np.argmin(dist))
                if dist[j] <= threshold:
                    taken[j] = True
                    ok = True
            scored.append((d.score, ok))
    if not scored:
        return DetResult(float("nan"), 0.0, 0.0, 0, n_gt)
    scored.sort(key=lambda e: -e[0])
    tp = np.cumsum([ok for _, ok in scored])
    fp = np.cumsum([not ok for _, ok in scored])
    recall = tp / max(n_gt, 1)
    precision = tp / (tp + fp)
    # all-points interpolated AP (PASCAL VOC 2010+)
    mrec = np.concatenate([[0.0], recall, [recall[-1]]])
    mpre = np.concatenate([[1.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    ap = float(((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]).sum())
    return DetResult(float(precision[-1]), float(recall[-1]), ap, len(scored), n_gt)


# --- events ---

def event_scores(
    truth: list[EventRec], hyp: list[EventRec], time_tol_ms: float = 2000.0, match_portal: bool = True,
    dist_tol_m: float = 1.0,
) -> EventResult:
    """Per event type: one-to-one matching by time (nearest first) within the tolerance;
    enter / exit must also name the same portal when match_portal; walk / stop must be
    within dist_tol_m (many people change state at any time; the place tells them apart)."""
    res = EventResult()
    kinds = sorted({e.event for e in truth} | {e.event for e in hyp})
    for k in kinds:
        T = [e for e in truth if e.event == k]
        H = [e for e in hyp if e.event == k]
        cand = []
        for i, a in enumerate(T):
            for j, b in enumerate(H):
                dt = abs(a.t_ms - b.t_ms)
                if dt > time_tol_ms:
                    continue
                if match_portal and k in ("enter", "exit") and a.portal and b.portal and a.portal != b.portal:
                    continue
                if k in ("walk", "stop") and math.hypot(a.x - b.x, a.y - b.y) > dist_tol_m:
                    continue
                cand.append((dt, i, j))
        cand.sort()
        ut, uh = set(), set()
        for _, i, j in cand:
            if i not in ut and j not in uh:
                ut.add(i)
                uh.add(j)
        res.per_event[k] = (len(ut), len(H) - len(uh), len(T) - len(ut))
    return res


# --- following ---

@dataclass
class TargetScore:
    """A follower's target (target.csv) against where the person is, frame by frame."""

    labelled: int = 0  # frames with the person in view
    held: int = 0  # ... with a target held
    on: int = 0  # ... the target within the threshold of the person
    wrong: int = 0  # ... the target off the person and within the threshold of someone else
    switches: int = 0  # changes of the target's track id while the person is in view

    def __add__(self, o: TargetScore) -> TargetScore:
        return TargetScore(self.labelled + o.labelled, self.held + o.held, self.on + o.on, self.wrong + o.wrong,
                           self.switches + o.switches)


def score_target(person: Frames, target: Frames, threshold: float = 0.5, others: Frames | None = None) -> TargetScore:
    """Frames are matched by their exact time. `person`: where the followed person is in each
    labelled frame (several objects: any of them counts, e.g. labels that do not say who is
    who; don't-care objects do not count); `others`: the people who are not the person."""
    s = TargetScore()
    last_id = None
    for t in sorted(person):
        me = [o for o in person[t] if o.care]
        if not me:
            continue
        s.labelled += 1
        held = target.get(t)
        if not held:
            continue
        tg = held[0]
        s.held += 1
        on = min(math.hypot(o.x - tg.x, o.y - tg.y) for o in me) <= threshold
        s.on += on
        s.wrong += not on and any(math.hypot(o.x - tg.x, o.y - tg.y) <= threshold for o in (others or {}).get(t, []))
        s.switches += last_id is not None and tg.id != last_id
        last_id = tg.id
    return s
