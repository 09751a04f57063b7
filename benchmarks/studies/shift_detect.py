"""Each shift on its own: the detector's AP and the shipped rule's accepted-right share per shift.

    python benchmarks/studies/shift_detect.py --bench DIR [DIR ...] [--split test] [--top-k 10]
        [--images N] [--no-verify] [--weights W] [--rotations 0 90 180 270] [--scales 1 0.5]
        [--calibrate-scores]

DIR from ``flowverify bench generate [--shift realistic]``. The detector (``--weights``, top k per
image; ``--rotations`` / ``--scales``: its settings, :mod:`flowverify.detect.api`) runs on the
split's scenes (``--calibrate-scores``: its scores calibrated per object over them,
:mod:`flowverify.detect.calibration`); the shipped verifier (verdict mode) on its detections. For a
shift kind K (``shifts`` of each ground-truth box, ``scenes/shifts.py``): the ground-truth boxes
without K become crowd (a detection of them is neither right nor wrong), so "AP" is the mAP over
the objects that have a box with K, and "right" the detections matched to a box with K; the
accepted-right share is how many of those the shipped rule passes. Rows "all" (every box) and
"none" (the boxes without a per-object shift). Also the AP of each object and the share of
objects with AP < 0.2 on the whole split. Detections and verdicts are written under
DIR/SPLIT/shift_detect/ and reused.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate import CocoEvaluator
from flowverify.experiments.results import LOW_AP, low_ap_share
from flowverify.formats import load_detections, load_ground_truth, load_templates
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.scenes.shifts import SHIFTS
from flowverify.verify.objects import load_objects

PER_OBJECT = [s.name for s in SHIFTS if s.unit == "object" and s.name != "unseen_view"]


def _settings(args) -> dict:
    """The detector's settings from the command line (None: its defaults)."""
    out = {}
    if args.rotations is not None:
        out["rotations"] = tuple(args.rotations)
    if args.scales is not None:
        out["scales"] = tuple(args.scales)
    return out


def _detect(bench: Path, split: str, images: list, args, out: Path) -> Path:
    settings = _settings(args)
    tag = "".join(
        f"_{k}{'-'.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in settings.items()
    )
    tag += "_calibrated" if args.calibrate_scores else ""
    path = out / f"detections_{Path(args.weights).stem}{tag}_top{args.top_k}_{len(images)}.json"
    if not path.exists():
        from flowverify.detect.api import Detector
        from flowverify.detect.batch import detect_images
        from flowverify.detect.calibration import calibrated_batch, detector_cut

        cut = detector_cut(args.top_k, args.calibrate_scores)
        detector = Detector.from_pretrained(args.weights, **cut, **settings)
        detector.enroll(load_objects(load_templates(bench / f"objects_{split}.json"), bench))
        records, skipped, sec = detect_images(detector, images, bench)
        print(f"  detector: {sec * 1000:.0f} ms per image, {len(skipped)} skipped")
        if args.calibrate_scores:
            records = calibrated_batch(records, images, skipped, args.top_k)
        write_json_atomic(path, records)
    return path


def _passed(bench: Path, split: str, dets, images: list, path: Path, jobs: int) -> np.ndarray:
    if not path.exists():
        from flowverify.verify.batch import image_paths_from_coco, verify_detections
        from flowverify.verify.verifier import Verifier

        objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench)
        verdicts, _ = verify_detections(
            Verifier(objects), dets, image_paths_from_coco({"images": images}, bench), jobs=jobs
        )
        write_json_atomic(path, [bool(v is not None and v.passed) for v in verdicts])
    return np.array(read_json(path), bool)


def _only(gt: dict, keep) -> dict:
    """The ground truth with every box that ``keep`` refuses made crowd."""
    anns = [a if keep(a) else {**a, "iscrowd": 1} for a in gt["annotations"]]
    return {**gt, "annotations": anns}


def report(bench: Path, args) -> None:
    split = args.split
    gt_json = read_json(bench / split / "gt.json")
    images = gt_json["images"][: args.images] if args.images else gt_json["images"]
    ids = {im["id"] for im in images}
    gt_json = {
        **gt_json,
        "images": images,
        "annotations": [a for a in gt_json["annotations"] if a["image_id"] in ids],
    }
    out = bench / split / "shift_detect"
    out.mkdir(exist_ok=True)
    write_json_atomic(out / "gt.json", gt_json)
    dets_path = _detect(bench, split, images, args, out)
    gt = load_ground_truth(out / "gt.json")
    dets = load_detections(dets_path, gt)
    passed = None
    if not args.no_verify:
        name = f"passed_{dets_path.stem}.json"
        passed = _passed(bench, split, dets, images, out / name, args.jobs)
    whole = CocoEvaluator(gt, dets).evaluate()
    aps = {gt.category_names.get(c, str(c)): row["ap"] for c, row in whole.per_class.items()}
    summary = read_json(bench / "summary.json")
    print(
        f"\n{bench.name} ({summary['family']}, shift {summary.get('shift')}), {split}: "
        f"{len(images)} scenes, top {args.top_k}; detector mAP {whole.map:.3f}, share of "
        f"objects with AP < {LOW_AP:g}: {low_ap_share(aps):.2f} ({len(aps)} objects)"
    )
    print("| boxes with | boxes | detector AP | right detections | accepted-right share |")
    print("|---|---|---|---|---|")
    kinds = {
        "all": lambda a: True,
        "none": lambda a: not any(k in a.get("shifts", {}) for k in PER_OBJECT),
    }
    kinds.update(
        {
            s.name: (lambda a, n=s.name: n in a.get("shifts", {}))
            for s in SHIFTS
            if s.name != "unseen_view"
        }
    )
    for name, keep in kinds.items():
        sub = _only(gt_json, keep)
        n = sum(1 for a in sub["annotations"] if not a["iscrowd"])
        if not n:
            continue
        path = out / f"gt_{name}.json"
        write_json_atomic(path, sub)
        sub_gt = load_ground_truth(path)
        ev = CocoEvaluator(sub_gt, load_detections(dets_path, sub_gt))
        tp = ev.match().tp
        share = f"{passed[tp].mean():.2f}" if passed is not None and tp.any() else "-"
        print(f"| {name} | {n} | {ev.evaluate().map:.3f} | {int(tp.sum())} | {share} |")
    print("\n| object | AP |\n|---|---|")
    for name, ap in aps.items():
        print(f"| {name} | {ap:.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, nargs="+", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument("--images", type=int, default=None, help="the first N scenes")
    parser.add_argument("--weights", default="detector-s1")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--no-verify", action="store_true")
    parser.add_argument(
        "--rotations", type=int, nargs="+", help="the detector's template rotations"
    )
    parser.add_argument("--scales", type=float, nargs="+", help="the detector's scene scales")
    parser.add_argument(
        "--calibrate-scores",
        action="store_true",
        help="scores calibrated per object over the split's scenes (flowverify.detect.calibration)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for bench in args.bench:
        report(bench, args)


if __name__ == "__main__":
    main()
