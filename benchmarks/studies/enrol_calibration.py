"""Would a per-object calibration at enrolment help the verification probability? A probe.

    python benchmarks/studies/enrol_calibration.py --experiment DEMO --family eth80-shifted [--split val]

At enrolment the only wrong crops to hand are the other enrolled objects' template photos. For
every object of the split this scores its templates' FSame on each other object's template photos
(the box of its mask), then normalises the detector's detections of that object on the split by
those negatives (``(FSame - mean) / sd`` and ``FSame - mean``) and prints the AUROC of right
against wrong detections before and after, what the z-scored FSame adds to the verification
probability's mAP (2-fold by image), and the seconds spent per object. ``DEMO`` is a
``flowverify demo --shift both`` (or ``experiment``) folder: its benchmark and its FlowVerify
score files of the split are read, nothing is written.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.auroc import auroc
from flowverify.experiments.config import COMBINER_FEATURES
from flowverify.experiments.probability import evidence, labels
from flowverify.formats.coco import Detections, load_detections, load_ground_truth
from flowverify.formats.scores import load_scores
from flowverify.verify.config import VerifyConfig
from flowverify.verify.objects import load_objects
from flowverify.verify.probability import Combiner, fit
from flowverify.verify.verifier import Verifier


def negatives(objects: dict, weights: str) -> tuple[dict[int, list[float]], float]:
    """``{object: its FSame on every other object's template photos}``, seconds per object."""
    only_fsame = Combiner(("FSame",), (1.0,), 0.0, (0.0,), (1.0,))  # scores FSame, every view
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fsame.json"
        path.write_text(json.dumps(only_fsame.to_json()))
        decision = {
            "decision": "relative-2026",
            "decisions": {"relative-2026": {"combiner": str(path)}},
        }
        config = VerifyConfig.from_dict({**decision, "one_per_image": False})
        verifier = Verifier(objects, "flowmatchnet", config, weights=weights)
        verifier.prepare(objects)
        found: dict[int, list[float]] = {c: [] for c in objects}
        t0 = time.perf_counter()
        for src, obj in objects.items():
            for k, (image, mask) in enumerate(zip(obj.images, obj.masks, strict=True)):
                ys, xs = np.nonzero(mask)
                box = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                records = [
                    {"image_id": f"{src}_{k}", "category_id": c, "bbox": [float(b) for b in box]}
                    | {"score": 0.5, "id": i}
                    for i, c in enumerate(objects)
                    if c != src
                ]
                verdicts = verifier.verify(image, Detections.from_records(records))
                for r, v in zip(records, verdicts, strict=True):
                    found[r["category_id"]].append(float(np.nanmax(v.scores["FSame"])))
        seconds = (time.perf_counter() - t0) / max(len(objects), 1)
    return found, seconds


def _combiner_gain(ev, z: np.ndarray, right: np.ndarray, known: np.ndarray) -> tuple:
    """mAP of the shipped features' combiner, and with ``z`` as one more feature, each fitted on
    one half of the images and applied to the other (2-fold)."""
    names = list(COMBINER_FEATURES)
    base = ev.x(names)
    order = {image: k for k, image in enumerate(sorted(set(ev.dets.image_ids), key=str))}
    fold = np.array([order[i] % 2 for i in ev.dets.image_ids])
    out = []
    for x in (base, np.c_[base, z]):
        p = np.zeros(len(z))
        for k in (0, 1):
            train = (fold != k) & known
            model = fit([f"x{j}" for j in range(x.shape[1])], x[train], right[train])
            p[fold == k] = model.probability(x[fold == k])
        out.append(ev.evaluator.evaluate(p).map)
    return tuple(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", type=Path, required=True, help="a demo's folder")
    parser.add_argument("--family", default="eth80-shifted", help="a family label of the demo")
    parser.add_argument("--split", default="val")
    parser.add_argument("--weights", default="flowmatchnet-s2c")
    args = parser.parse_args()
    summary = json.loads((args.experiment / "summary.json").read_text())
    bench = Path(summary["families"][args.family]["bench"])
    objects = load_objects(bench / f"objects_{args.split}.json")
    found, seconds = negatives(objects, args.weights)
    gt = load_ground_truth(bench / args.split / "gt.json")
    folder = args.experiment / args.family / args.split
    dets = load_detections(folder / "detections.json", gt)
    tables = {"FSame": load_scores(folder / "flowmatchnet" / "FSame.json", dets, "FSame")}
    ev = evidence(args.family, CocoEvaluator(gt, dets), tables)
    right, known = labels(ev.evaluator)
    wrong = known & ~right
    same, cats = ev.best["FSame"], dets.category_ids
    z, shifted = same.copy(), same.copy()
    print("| object | negatives: mean / sd | split: wrong mean | split: right mean |")
    print("|---|---|---|---|")
    for c, obj in objects.items():
        mine = cats == c
        mu, sd = float(np.mean(found[c])), float(np.std(found[c])) + 1e-3
        z[mine], shifted[mine] = (same[mine] - mu) / sd, same[mine] - mu
        w = same[mine & wrong].mean() if (mine & wrong).any() else float("nan")
        r = same[mine & right].mean() if (mine & right).any() else float("nan")
        print(f"| {obj.name} | {mu:.3f} / {sd:.3f} | {w:.3f} | {r:.3f} |")
    gain = _combiner_gain(ev, z, right, known)
    print(
        f"\nIn the verification probability ({', '.join(COMBINER_FEATURES)}; 2-fold by image, "
        f"even and odd images in sorted order): mAP {gain[0]:.3f}, with the z-scored FSame "
        f"added {gain[1]:.3f}"
    )
    print(
        f"\nFSame AUROC on {args.family} {args.split}, right against wrong: as scored "
        f"{auroc(same[right], same[wrong]):.3f}, minus the negatives' mean "
        f"{auroc(shifted[right], shifted[wrong]):.3f}, z against them {auroc(z[right], z[wrong]):.3f}"
        f"; {seconds:.1f} s per object ({len(objects)} objects)"
    )


if __name__ == "__main__":
    main()
