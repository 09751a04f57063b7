"""The detector's quality on a benchmark split: mAP@0.5, max precision, and its confident false
positives by kind (look-alike, other object, poor box, background).

    python benchmarks/detector_quality.py --bench runs/bench/synthetic-small [--split test]
        [--top-k 100] [--out dets.json]

"Confident" = the N highest-scoring detections of the split, N = the number of (non-crowd)
ground-truth boxes: the operating point where the detector has said "found" as often as there
are objects. Detections are written (``--out``) so ``flowverify evaluate`` reproduces the figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from flowverify.detect.api import Detector
from flowverify.detect.batch import detect_images
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.fp_kinds import count_kinds, fp_kinds
from flowverify.formats import load_detections, load_ground_truth, load_templates
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.scenes.family import look_alike_groups
from flowverify.verify.objects import load_objects


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--top-k", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--weights", default="detector-s1")
    parser.add_argument("--out", help="write the detections here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bench = Path(args.bench)
    objects_file = bench / f"objects_{args.split}.json"
    detector = Detector.from_pretrained(args.weights, top_k=args.top_k)
    detector.enroll(load_objects(load_templates(objects_file), bench))
    gt_path = bench / args.split / "gt.json"
    records, skipped, sec = detect_images(detector, read_json(gt_path)["images"], bench)
    out = Path(args.out) if args.out else bench / args.split / "detector_results.json"
    write_json_atomic(out, records)
    gt = load_ground_truth(gt_path)
    dets = load_detections(out, gt)
    evaluator = CocoEvaluator(gt, dets)
    result = evaluator.evaluate()
    flags = evaluator.match()
    groups = look_alike_groups(objects_file)
    kinds = fp_kinds(gt, dets, flags, groups)
    n_gt = int((gt.ann_iscrowd == 0).sum())
    confident = np.zeros(len(dets), bool)
    confident[np.argsort(-dets.scores, kind="stable")[:n_gt]] = True
    counts = count_kinds(kinds, confident)
    tp = int((flags.tp & confident).sum())
    print(
        f"{bench.name} {args.split}: {len(records)} detections (top-{args.top_k}), {sec * 1000:.0f} ms/image"
    )
    print(f"mAP@0.5 {result.map:.3f}, max precision {result.max_precision:.3f}; wrote {out}")
    print(f"top {n_gt} detections (= ground-truth boxes): {tp} true positives, false positives:")
    print(" | ".join(f"{k}: {v}" for k, v in counts.items()))
    if skipped:
        print(f"skipped {len(skipped)} images: {skipped[:3]}")


if __name__ == "__main__":
    main()
