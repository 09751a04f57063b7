"""The ``absolute-2026`` combiners: their features, weights and operating points chosen on the
val halves only (LM-O val, and the benchmark families' val splits of a demo run), what ships as
``src/flowverify/verify/weights/absolute.json`` (boxes) and ``absolute_claims.json`` (claims:
whole-photo boxes, no box-fit evidence).

    python benchmarks/fit_absolute.py --lmo real/lmo [--demo demo] [--pool] [--write]

Every source is a val split: LM-O's (``flowverify bench lmo``'s ``val-topK`` stage) and each
family's (``eth80``, ``synthetic``, their ``-shifted`` variants) from the demo's stages. The
combiners are fitted on LM-O val, the real photos (``--pool``: on every source, each weighing
the same), and compared with ``relative-2026`` on every source. Pooled, the fit raised the
families' val mAP and lowered the share of accepted boxes right on LM-O val from 81 % to 52 %
(with LM-O weighing half or 70 % of the fit: 62 % and 72 %): the real photos decided, and the
shipped combiners are LM-O val's. For the
boxes' combiner a box is right when its IoU with an instance of its object is at least 0.5,
whatever the other boxes (:func:`flowverify.experiments.real_report.box_labels`); for the
claims' combiner, when at least half of an instance of its object lies inside it (a claim asks
whether the object is there, not how well the box fits: :func:`presence_labels`). Each source weighs the same in the fit
(real photos as much as each family). The feature sets are compared by their log loss in
2-fold cross-validation by image; the best is fitted on all of val. The operating point is the
calibrated probability's own meaning, more likely right than wrong (``OPERATING_POINT``, 0.5):
a point set for 90 % right on LM-O val (0.8) accepted nothing in the README's one-object
quickstart, whose object has no rival; the table of ``POINTS`` printed on each val source says
what a stricter ``--min-probability`` gives.

No feature compares a box with the caller's other boxes, and neither SimObj nor the
detector's score is read: the verdict holds for a box alone and for any detector's boxes (a
claim's "score" is whatever its caller says). FRigid is left out for RANSAC's cost. The claims'
combiner reads no box-fit test (FFit, FRec, FPrec): a whole-photo claim has no box to fit.

Beside each combiner it prints, on every val source, the mAP (duplicates ranked after the
others) and what is accepted at its operating point, next to today's ``relative-2026``: what
chooses the default.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from flowverify.experiments.real_report import Split, box_labels, load_split, presence_labels
from flowverify.formats.atomic import write_json_atomic
from flowverify.rule import one_per_image
from flowverify.verify.probability import features, fit

CLAIM_SETS = (
    ("FSame", "FRival"),
    ("FSame", "FRival", "FFeat"),
    ("FSame", "FRival", "FFeat", "FColor"),
    ("FSame", "FRival", "FFeat", "FColor", "FTex"),
)
BOX_SETS = (
    *((*s, "FFit") for s in CLAIM_SETS),
    ("FSame", "FRival", "FFit", "FRec"),
    ("FSame", "FRival", "FFit", "FRec", "FPrec"),
)
POINTS = tuple(np.round(np.arange(0.5, 0.96, 0.05), 2))
OPERATING_POINT = 0.5
L2 = 1.0
FAMILIES = ("eth80", "synthetic", "eth80-shifted", "synthetic-shifted")


def sources(lmo: Path, demo: Path | None) -> dict[str, Split]:
    """``{label: val split}`` of LM-O and of each family the demo has."""
    stage = sorted(lmo.glob("val-top*"))
    if not stage:
        raise SystemExit(f"no val stage under {lmo}: run flowverify bench lmo first")
    out = {"lmo val": load_split(lmo / "bench" / "val" / "gt.json", stage[-1])}
    for family in FAMILIES if demo else ():
        base, _, shift = family.partition("-")
        benches = [
            b
            for b in sorted((demo / "bench").glob(f"{base}-*"))
            if b.name.endswith("-realistic") == bool(shift)
        ]
        folder = demo / family / "val"
        if benches and (folder / "flowmatchnet" / "verified.json").exists():
            out[f"{family} val"] = load_split(benches[0] / "val" / "gt.json", folder)
    return out


def table(split: Split, names, labels=box_labels) -> tuple:
    """``(x, right, known, fold)`` of a split's detections (fold: 2 halves by image)."""
    d = split.dets
    x = features(names, split.best, d.scores, d.image_ids, d.category_ids)
    right, known = labels(split.gt, d)
    images = sorted(set(d.image_ids), key=str)
    half = {img: k % 2 for k, img in enumerate(images)}
    return x, right, known, np.array([half[i] for i in d.image_ids])


def pooled(data: dict, names, labels=box_labels) -> tuple:
    """Every source's rows together, each source weighing the same."""
    xs, ys, ws, folds, src = [], [], [], [], []
    for k, split in enumerate(data.values()):
        x, right, known, fold = table(split, names, labels)
        keep = known & ~np.isnan(x).any(axis=1)
        xs.append(x[keep])
        ys.append(right[keep])
        ws.append(np.full(keep.sum(), 1.0 / max(keep.sum(), 1)))
        folds.append(fold[keep])
        src.append(np.full(keep.sum(), k))
    w = np.concatenate(ws)
    return (
        np.concatenate(xs),
        np.concatenate(ys),
        w / w.mean(),
        np.concatenate(folds),
        np.concatenate(src),
    )


def cv_loss(data: dict, names, labels=box_labels) -> float:
    x, y, w, fold, _ = pooled(data, names, labels)
    loss = 0.0
    for f in (0, 1):
        model = fit(names, x[fold != f], y[fold != f], l2=L2, weight=w[fold != f])
        p = np.clip(model.probability(x[fold == f]), 1e-6, 1 - 1e-6)
        yy, ww = y[fold == f], w[fold == f]
        loss += float(-(ww * (yy * np.log(p) + (1 - yy) * np.log(1 - p))).sum())
    return loss / w.sum()


def accepted_precision(split: Split, model, point: float, labels=box_labels) -> tuple:
    d = split.dets
    p = model.score(split.best, d.scores, d.image_ids, d.category_ids)
    passed = one_per_image(p > point, d.image_ids, d.category_ids, p)
    right, _ = labels(split.gt, d)
    n = int(passed.sum())
    return n, float(right[passed].mean()) if n else None


def choose(data: dict, sets, what: str, command: str, labels=box_labels):
    """The combiner of the set of ``sets`` of least 2-fold log loss, fitted on all of val, at
    :data:`OPERATING_POINT`; what each of ``POINTS`` would accept on each source, printed."""
    losses = {names: cv_loss(data, names, labels) for names in sets}
    print(f"\n{what}:")
    for names, loss in losses.items():
        print(f"| {', '.join(names)} | 2-fold log loss {loss:.4f} |")
    names = min(losses, key=losses.get)
    x, y, w, _, _ = pooled(data, names, labels)
    counts = {k: len(v.dets) for k, v in data.items()}
    model = fit(names, x, y, l2=L2, weight=w, fitted_on={"val": counts, "l2": L2})
    for point in POINTS:
        rows = {k: accepted_precision(v, model, point, labels) for k, v in data.items()}
        print(f"point {point:.2f}: accepted, right " + json.dumps(rows))
    chosen = OPERATING_POINT
    made_by = (
        f"{command}: the {what}; features chosen by 2-fold log loss on the val halves, fitted "
        "on all of them (each source weighing the same), operating point 0.5"
    )
    shipped = type(model)(**{**model.__dict__, "min_probability": chosen, "made_by": made_by})
    print(f"chose {names} at {chosen}")
    return shipped


def compare(data: dict, boxes) -> None:
    """mAP and what is accepted on each val source: relative-2026 against absolute-2026."""
    from flowverify.verify.decisions.absolute import Absolute
    from flowverify.verify.decisions.relative import Relative

    print("\n| val source | decision | mAP | accepted | right |\n|---|---|---|---|---|")
    for label, split in data.items():
        d = split.dets
        for decision, model in ((Relative, Relative.model("shipped")), (Absolute, boxes)):
            name = decision.name
            _, rank = decision.on_tables(model, split.best, d)
            n, right = accepted_precision(split, model, model.min_probability)
            share = "-" if right is None else f"{right:.3f}"
            print(
                f"| {label} | {name} | {split.evaluator.evaluate(rank).map:.3f} | {n} | {share} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lmo", type=Path, required=True, help="flowverify bench lmo's --out")
    parser.add_argument("--demo", type=Path, help="a demo run's --out (the families' val splits)")
    parser.add_argument("--pool", action="store_true", help="fit on every val source")
    parser.add_argument("--write", action="store_true", help="write the shipped files")
    args = parser.parse_args()
    data = sources(args.lmo, args.demo)
    print("sources:", ", ".join(f"{k} ({len(v.dets)} boxes)" for k, v in data.items()))
    fit_on = data if args.pool else {"lmo val": data["lmo val"]}
    command = "python benchmarks/fit_absolute.py --lmo real/lmo" + (" --pool" if args.pool else "")
    boxes = choose(fit_on, BOX_SETS, "boxes' combiner", command)
    claims = choose(fit_on, CLAIM_SETS, "claims' combiner", command, presence_labels)
    compare(data, boxes)
    if args.write:
        weights = Path(__file__).resolve().parents[1] / "src" / "flowverify" / "verify" / "weights"
        write_json_atomic(weights / "absolute.json", boxes.to_json(), indent=2)
        write_json_atomic(weights / "absolute_claims.json", claims.to_json(), indent=2)


if __name__ == "__main__":
    main()
