"""`peopleflow detector train|eval`: the boosted leg detector's model (Arras et al. 2007).

    peopleflow detector train --positive BAG... --negative BAG[:TOPIC]... --out MODEL.json
        [--rounds N] [--distance] [--features NAME,...] [--jump-m M] [--radius-m R]
        [--labels CSV --capture MCAP --sensor ID]
    peopleflow detector eval --model MODEL.json --positive BAG... --negative BAG[:TOPIC]...
        [--json F] [--env NAME=FILE[:TOPIC],FILE... ...] [--rounds N]
        [--labels CSV --capture MCAP --sensor ID]

Positive bags are `leg_tracker` bags pairing `/training_scan` with `/leg_cluster_positions`
(`BAG:TOPIC` names another scan topic); a negative bag holds no people, and `BAG:TOPIC`
picks one of its LaserScan topics (default: every one). A user's own recording trains
and tests too: `--capture` (a peopleflow capture, MCAP) with `--sensor` (its id) and
`--labels`, a CSV of leg centres `t_ms,x_m,y_m` in the sensor frame (an optional header
line; a row with x_m,y_m empty marks a scan without people). Each labelled scan's segments
near a label are legs and the others are not (so label every leg of the scans you name);
io/leg_bags.py has the details.

Every segment of every scan (leg_features.py: jumps of 18 cm, segments of two points or
more) is labelled as algorithms/boosted.py says (within 0.25 m of a label: a leg; in a
people-free recording: not; in a positive leg_tracker scan but near no label: left out,
the labels being automatic within a window), and described by the paper's 14 features
(`--distance` adds the range of the centroid, `--features` picks others). Training is
AdaBoost on decision stumps (scikit-learn) with each class given half of the weight; the
model is plain JSON and detection reads it with numpy alone (peopleflow/models/legs.json
is the shipped one, which `detector = "boosted"` uses by default). Inputs are read in sorted
order and the boosting is seeded, so the same inputs give the same model, byte for byte.

`eval` prints the confusion matrix in the paper's form (rows: person / no person, the
counts and their share of the row) and the accuracy (tp + tn) / all, and the model's five
features of most stump weight (the paper's Table V). `--json F` writes tp, fn, fp, tn,
accuracy and the rest. Each `--env NAME=FILE,...` names an environment (its files sorted
into positive and negative by their topics: a bag with /leg_cluster_positions is
positive); with two or more, a model is trained on each environment (the evaluated
model's recipe: features, jump, rounds, unless --rounds) and tested on every one, the
cross-environment table of the paper (a model tested on its own training data is marked
`*`: in-sample).

The shipped model, services/peopleflow/models/legs.json, is built by `make model`, which
runs exactly this (90 s on one core), from the project root:

    .venv/bin/peopleflow detector train --rounds 1000 --out services/peopleflow/models/legs.json \
        --positive ../shared/data/leg_tracker/positive_1_extracted.bag ../shared/data/leg_tracker/positive_2_extracted.bag \
            ../shared/data/leg_tracker/positive_3_extracted.bag ../shared/data/leg_tracker/positive_6_extracted.bag \
        --negative ../shared/data/leg_tracker/negative_2.bag:/left_scan ../shared/data/leg_tracker/negative_2.bag:/right_scan

The split: training on positive bags 1, 2, 3 (the scene of bags 1-4) and 6 (the scene
of bags 6-7), and on negative_2's left and right lasers; testing on what it never saw,
positive bags 4 and 7 (one of each scene) and negative_2's rear laser:

    .venv/bin/peopleflow detector eval --model services/peopleflow/models/legs.json \
        --positive ../shared/data/leg_tracker/positive_4_extracted.bag ../shared/data/leg_tracker/positive_7_extracted.bag \
        --negative ../shared/data/leg_tracker/negative_2.bag:/rear_scan

which gave (2026-12-16): of 905 leg segments 785 classified person (86.7 %), of 15,334
others 13,645 classified no person (89.0 %), accuracy 88.9 %: short of the 90 % aimed
at. The stumps are near what these features allow here: on their own training data they
score 91.2 % (person 93.8 %, no person 91.1 %), and the staged scores of one training run
on the same split went 88.0 % at 400 stumps, 88.9 % at 1,000, 89.5 % at 1,500. With
`--distance`: 88.3 % (person 88.1 %, no person 88.4 %), the distance becoming the heaviest
feature (0.22), probably learning the labeller's 5 m window more than people: not shipped.

Exit status 0; 2 with one line for a user's mistake (a missing file, a bag without the
topic, a bad labels line, a model that is none, nothing to train on).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError, check_writable_file

ROUNDS = 500


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    t = sub.add_parser("train", help="train a leg model on labelled bags (and a labelled capture)",
                       description="Train a boosted leg model. Paths are relative to the current folder.")
    _inputs(t)
    t.add_argument("--out", required=True, type=Path, metavar="MODEL.json", help="the model file to write")
    t.add_argument("--rounds", type=int, default=ROUNDS, metavar="N", help=f"boosting rounds (stumps; default {ROUNDS})")
    t.add_argument("--distance", action="store_true", help="add the distance from the sensor as a 15th feature")
    t.add_argument("--features", metavar="NAME,...", help="the features to use (default: the paper's 14)")
    t.add_argument("--jump-m", type=float, default=0.18, metavar="M", help="segmentation jump distance (default 0.18 m)")
    t.add_argument("--radius-m", type=float, default=0.25, metavar="R",
                   help="a segment whose centroid is this near a label is a leg (default 0.25 m)")
    e = sub.add_parser("eval", help="confusion matrix, accuracy and best features of a leg model on labelled bags",
                       description="Evaluate a boosted leg model. Paths are relative to the current folder.")
    e.add_argument("--model", required=True, type=Path, metavar="MODEL.json", help="the model to evaluate")
    _inputs(e)
    e.add_argument("--json", type=Path, metavar="F", help="also write the figures to this JSON file")
    e.add_argument("--env", action="append", default=[], metavar="NAME=FILE,FILE",
                   help="an environment (repeat): with two or more, train on each and test on each")
    e.add_argument("--rounds", type=int, metavar="N", help="rounds of the --env models (default: the model's)")
    e.add_argument("--radius-m", type=float, metavar="R", help="label radius (default: the model's, else 0.25 m)")


def _inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--positive", nargs="+", action="extend", default=[], metavar="BAG",
                   help="leg_tracker bags with /training_scan and /leg_cluster_positions")
    p.add_argument("--negative", nargs="+", action="extend", default=[], metavar="BAG[:TOPIC]",
                   help="bags without people (default: every LaserScan topic of the bag)")
    p.add_argument("--labels", type=Path, metavar="CSV", help="leg labels t_ms,x_m,y_m of --capture (sensor frame)")
    p.add_argument("--capture", type=Path, metavar="MCAP", help="a peopleflow capture the labels speak of")
    p.add_argument("--sensor", metavar="ID", help="the sensor of --capture that the labels are in")


# ---------------------------------------------------------------- the data


@dataclass
class Source:
    """One input: a bag (and topic), or a capture with its labels, with what it gave."""

    kind: str  # "positive" | "negative" | "labels"
    path: Path
    topic: str | None = None
    labels: Path | None = None
    sensor: str | None = None
    scans: list = field(default_factory=list)

    @property
    def name(self) -> str:
        if self.kind == "labels":
            return f"{self.path}:{self.sensor} + {self.labels}"
        return f"{self.path}:{self.topic}" if self.topic else str(self.path)

    def load(self) -> Source:
        from ..io import leg_bags as lb

        if self.kind == "positive":
            self.scans = lb.read_positive(self.path, self.topic or lb.SCAN_TOPIC)
        elif self.kind == "negative":
            self.scans = lb.read_negative(self.path, self.topic)
        else:
            assert self.labels is not None and self.sensor is not None
            self.scans = lb.read_capture_labels(self.path, self.sensor, self.labels)
        if not self.scans:
            raise UserError(f"{self.name}: no scans")
        return self

    def provenance(self) -> dict:
        d = {"kind": self.kind, "file": self.path.name, "sha256": _sha256(self.path)[:16], "scans": len(self.scans)}
        if self.topic:
            d["topic"] = self.topic
        if self.kind == "labels":
            d.update(sensor=self.sensor, labels=self.labels.name, labels_sha256=_sha256(self.labels)[:16])
        return d


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sources(args: argparse.Namespace) -> list[Source]:
    """The inputs of the command line, in a fixed order (sorted by kind, file, topic)."""
    from ..io.leg_bags import parse_bag_arg

    out: list[Source] = []
    for kind in ("positive", "negative"):
        for arg in getattr(args, kind):
            path, topic = parse_bag_arg(arg)
            out.append(Source(kind, path, topic))
    if args.labels is not None or args.capture is not None or args.sensor is not None:
        if args.labels is None or args.capture is None or args.sensor is None:
            raise UserError("--labels, --capture and --sensor go together")
        out.append(Source("labels", args.capture, labels=args.labels, sensor=args.sensor))
    # the same inputs in any order give the same model; a file given twice counts once
    uniq = {(s.kind, s.path.name, str(s.path.resolve()), s.topic or "", str(s.labels or ""), s.sensor or ""): s
            for s in out}
    return [uniq[k] for k in sorted(uniq)]


@dataclass
class Dataset:
    X: np.ndarray
    y: np.ndarray
    per_source: list[dict]


def dataset(srcs: list[Source], names: list[str], jump_m: float, radius_m: float) -> Dataset:
    """Features and labels of every labelled segment of the sources (boosted.label_segments)."""
    from ..algorithms import boosted
    from ..algorithms import leg_features as lf

    dist = lf.DISTANCE in names
    every = lf.feature_names(dist)
    cols = np.array([every.index(n) for n in names], dtype=np.intp)
    xs, ys, per = [], [], []
    for s in srcs:
        npos = nneg = nunk = 0
        for sc in s.scans:
            seg, X = lf.scan_features(sc.ranges, sc.angles, sc.prev, sc.dt_s, jump_m, dist)
            if seg.count == 0:
                continue
            lab = boosted.label_segments(seg.centroids(), sc.legs, radius_m, sc.labelled_all)
            keep = lab >= 0
            xs.append(X[keep][:, cols])
            ys.append(lab[keep].astype(np.int64))
            npos += int((lab == boosted.LEG).sum())
            nneg += int((lab == boosted.NOT_LEG).sum())
            nunk += int((lab == boosted.UNKNOWN).sum())
        per.append({**s.provenance(), "legs": npos, "non_legs": nneg, "left_out": nunk})
    if xs:
        X, y = np.vstack(xs), np.concatenate(ys)
    else:
        X, y = np.zeros((0, len(names))), np.zeros(0, np.int64)
    return Dataset(X, y, per)


def _feature_list(args: argparse.Namespace) -> list[str]:
    from ..algorithms import leg_features as lf

    if args.features:
        names = [n.strip() for n in args.features.split(",") if n.strip()]
        bad = [n for n in names if n not in lf.ALL_FEATURES]
        if bad or not names:
            raise UserError(f"--features: unknown {', '.join(bad) or '(none given)'} "
                            f"(choose from {', '.join(lf.ALL_FEATURES)})")
        if len(set(names)) != len(names):
            raise UserError("--features: a feature is named twice")
    else:
        names = list(lf.FEATURES)
    if args.distance and lf.DISTANCE not in names:
        names.append(lf.DISTANCE)
    return names


def train_model(data: Dataset, names: list[str], jump_m: float, radius_m: float, rounds: int):
    from ..algorithms.boosted import BoostedLegClassifier

    legs, non = int((data.y == 1).sum()), int((data.y == 0).sum())
    if legs == 0 or non == 0:
        raise UserError(f"nothing to train on: {legs} leg segments and {non} others (both are needed: "
                        "--positive bags or labels for legs, --negative bags or labelled scans for the others)")
    clf = BoostedLegClassifier(n_estimators=rounds, feature_names=names, jump_m=jump_m)
    clf.training = {"label_radius_m": radius_m}
    clf.fit(data.X, data.y)
    clf.training["sources"] = data.per_source
    del clf.sklearn_  # the JSON is the model
    return clf


# ---------------------------------------------------------------- train


def _train(args: argparse.Namespace) -> int:
    if args.rounds < 1:
        raise UserError(f"--rounds {args.rounds}: at least 1")
    if not args.jump_m > 0 or not args.radius_m > 0:
        raise UserError("--jump-m and --radius-m must be positive")
    names = _feature_list(args)
    out = check_writable_file(args.out)
    srcs = sources(args)
    if not srcs:
        raise UserError("nothing to train on: give --positive and --negative bags (or --labels with --capture)")
    t0 = time.perf_counter()
    for s in srcs:
        s.load()
    data = dataset(srcs, names, args.jump_m, args.radius_m)
    t1 = time.perf_counter()
    clf = train_model(data, names, args.jump_m, args.radius_m, args.rounds)
    t2 = time.perf_counter()
    out.write_text(clf.to_json(), encoding="utf-8")
    tr = clf.training
    print(f"{len(srcs)} sources, {sum(len(s.scans) for s in srcs)} scans: {tr['legs']} leg segments, "
          f"{tr['non_legs']} others ({sum(d['left_out'] for d in data.per_source)} left out, unlabelled); "
          f"features {t1 - t0:.1f} s")
    print(f"{tr['rounds']} stumps over {len(names)} features in {t2 - t1:.1f} s -> {out}")
    print("best features: " + ", ".join(f"{n} {w:.3f}" for n, w in clf.top_features(5)))
    return 0


# ---------------------------------------------------------------- eval


def confusion(y: np.ndarray, pred: np.ndarray) -> dict:
    tp = int(((pred == 1) & (y == 1)).sum())
    fn = int(((pred == 0) & (y == 1)).sum())
    fp = int(((pred == 1) & (y == 0)).sum())
    tn = int(((pred == 0) & (y == 0)).sum())
    n = tp + fn + fp + tn
    # a rate of nothing is None (null in the JSON)
    return {"tp": tp, "fn": fn, "fp": fp, "tn": tn, "segments": n,
            "accuracy": (tp + tn) / n if n else None,
            "person_rate": tp / (tp + fn) if tp + fn else None,
            "no_person_rate": tn / (tn + fp) if tn + fp else None}


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:5.1f} %" if b else "    - "


def _rate(r: float | None) -> str:
    return "-" if r is None else f"{100 * r:.1f}"


def print_confusion(c: dict, indent: str = "  ") -> None:
    tp, fn, fp, tn = c["tp"], c["fn"], c["fp"], c["tn"]
    if not c["segments"]:
        print(f"{indent}no labelled segments")
        return
    w = max(7, len(f"{max(tp, fn, fp, tn):,}"))
    print(f"{indent}{'':12s}  {'classified person':>{w + 10}s}  {'classified no person':>{w + 10}s}")
    print(f"{indent}{'person':12s}  {tp:>{w},} ({_pct(tp, tp + fn)})  {fn:>{w},} ({_pct(fn, tp + fn)})")
    print(f"{indent}{'no person':12s}  {fp:>{w},} ({_pct(fp, fp + tn)})  {tn:>{w},} ({_pct(tn, fp + tn)})")
    print(f"{indent}accuracy {100 * c['accuracy']:.2f} % of {c['segments']:,} segments "
          f"(person {_pct(tp, tp + fn).strip()}, no person {_pct(tn, fp + tn).strip()})")


def _env_sources(spec: str) -> tuple[str, list[Source]]:
    from ..io import leg_bags as lb
    from ..io import rosbag

    name, eq, files = spec.partition("=")
    name = name.strip()
    if not eq or not name or not files.strip():
        raise UserError(f"--env {spec!r}: expected NAME=FILE[:TOPIC],FILE...")
    out = []
    for arg in sorted(f.strip() for f in files.split(",") if f.strip()):
        path, topic = lb.parse_bag_arg(arg)
        if not path.exists():
            raise UserError(f"--env {name}: {path}: file not found")
        try:
            topics = {t for t, _ty, _n in rosbag.list_topics(path)}
        except Exception as e:  # noqa: BLE001 - rosbags' own errors for what is no bag
            raise UserError(f"--env {name}: {path}: cannot read as a ROS bag: {e}") from None
        positive = lb.LABEL_TOPIC in topics or lb.LABEL_TOPIC.lstrip("/") in topics
        out.append(Source("positive" if positive else "negative", path, topic))
    return name, out


def _eval(args: argparse.Namespace) -> int:
    from ..algorithms.boosted import BoostedLegClassifier

    try:
        clf = BoostedLegClassifier.load(args.model)
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.json is not None:
        check_writable_file(args.json, "--json")
    envs = [_env_sources(spec) for spec in args.env]
    if len({n for n, _ in envs}) != len(envs):
        raise UserError("--env: two environments of one name")
    srcs = sources(args)
    if not srcs and len(envs) < 2:
        raise UserError("nothing to evaluate on: give --positive and --negative bags (or --labels with --capture)")
    names = list(clf.feature_names or [])
    radius = args.radius_m or float(clf.training.get("label_radius_m", 0.25))
    report: dict = {"model": str(args.model), "features": names, "jump_m": clf.jump_m, "label_radius_m": radius}
    if srcs:
        for s in srcs:
            s.load()
        data = dataset(srcs, names, clf.jump_m, radius)
        c = confusion(data.y, clf.predict(data.X))
        print(f"{args.model}: {clf.training.get('rounds', len(clf.stump_feature))} stumps over {len(names)} features, "
              f"tested on {len(srcs)} sources, {sum(len(s.scans) for s in srcs)} scans")
        for d in data.per_source:
            src = d["file"] + (f":{d['topic']}" if "topic" in d else "")
            print(f"  {src}: {d['scans']} scans, {d['legs']} leg segments, {d['non_legs']} others"
                  + (f", {d['left_out']} left out" if d["left_out"] else ""))
        print_confusion(c)
        report.update(c)
        report["sources"] = data.per_source
    top = clf.top_features(5)
    print("best features (share of the stump weight): " + ", ".join(f"{n} {w:.3f}" for n, w in top))
    report["top_features"] = [{"name": n, "weight": w} for n, w in top]
    if len(envs) >= 2:
        report["cross_environment"] = _cross(envs, clf, radius, args.rounds)
    elif envs:
        print("--env: one environment only; give two or more for the cross-environment table", file=sys.stderr)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return 0


def _cross(envs: list[tuple[str, list[Source]]], clf, radius: float, rounds: int | None) -> dict:
    names = list(clf.feature_names)
    rounds = rounds or int(clf.training.get("rounds_asked", len(clf.stump_feature)))
    data = {}
    for name, srcs in envs:
        for s in srcs:
            s.load()
        data[name] = dataset(srcs, names, clf.jump_m, radius)
    models = {}
    for name, d in data.items():
        if (d.y == 1).any() and (d.y == 0).any():
            models[name] = train_model(d, names, clf.jump_m, radius, rounds)
    cells = []
    print(f"cross-environment ({rounds} stumps each; rows: trained on, columns: tested on; "
          "accuracy (person % / no person %); * in-sample):")
    width = max(24, *(len(n) for n in data))
    print("  " + f"{'':{width}s}" + "".join(f"  {n:>{width}s}" for n in data))
    for tr in data:
        row = f"  {tr:{width}s}"
        for te, d in data.items():
            if tr not in models:
                row += f"  {'-':>{width}s}"
                continue
            c = confusion(d.y, models[tr].predict(d.X))
            cells.append({"train": tr, "test": te, "in_sample": tr == te, **c})
            acc = f"{100 * c['accuracy']:.1f} % ({_rate(c['person_rate'])} / {_rate(c['no_person_rate'])})" \
                if c["segments"] else "-"
            row += f"  {acc:>{width - 1}s}{'*' if tr == te else ' '}"
        print(row + ("" if tr in models else "   (cannot train: needs legs and others)"))
    for cell in cells:
        if not cell["in_sample"]:
            print(f"  trained on {cell['train']}, tested on {cell['test']}:")
            print_confusion(cell, indent="    ")
    for name, m in models.items():
        print(f"  best features of {name}: " + ", ".join(f"{n} {w:.3f}" for n, w in m.top_features(5)))
    return {"rounds": rounds, "environments": {n: [s.name for s in srcs] for n, srcs in envs},
            "segments": {n: {"legs": int((d.y == 1).sum()), "non_legs": int((d.y == 0).sum())} for n, d in data.items()},
            "cells": cells,
            "top_features": {n: [{"name": a, "weight": w} for a, w in m.top_features(5)] for n, m in models.items()}}


def main(args: argparse.Namespace) -> int:
    if args.action == "train":
        return _train(args)
    return _eval(args)
