"""Is one detector configuration better than another on a split, or is it the photos? A paired
bootstrap over the split's photos of the difference in mAP@0.5 (top 100) and found @100.

    python benchmarks/detector_bootstrap.py --bench DIR --split val --configs A B
        [--draws 300] [--seed 0] [--weights W] [--precision P] [--threads 1] [--json OUT]

The detections are ``detector_recall.py``'s (``DIR/SPLIT/detector_recall/``, made there when
missing, with its measures: found @k from ``found_instances``, mAP@0.5 over the photo's best
100). Each draw takes as many photos as the split has, with replacement, the same photos for
both configurations, and measures both on them; the report is B - A on the whole split, its
95 % interval over the draws and the share of draws where B is ahead. A choice between named
configurations on a val split can then say whether its margin is larger than the photos'
spread.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

import _harness
from detector_recall import CONFIGS, best, detections
from flowverify.detect import PRECISIONS
from flowverify.evaluate import CocoEvaluator
from flowverify.experiments.real_report import found_instances
from flowverify.formats import load_ground_truth
from flowverify.formats.atomic import read_json
from flowverify.formats.coco import Detections


def _measure(
    gt: dict, anns: dict, tops: list[dict], sample: list, folder: Path
) -> list[tuple[float, float]]:
    """``[(mAP@0.5, found @100)]`` per configuration on the photos ``sample`` (ids, repeats
    allowed: each copy is a photo of its own); ``anns``: ``{image id: its annotations}``."""
    images = {im["id"]: im for im in gt["images"]}
    new_images, new_anns, dets = [], [], [[] for _ in tops]
    for j, i in enumerate(sample):
        new_images.append({**images[i], "id": j})
        for a in anns.get(i, []):
            new_anns.append({**a, "id": len(new_anns) + 1, "image_id": j})
        for c, by in enumerate(tops):
            dets[c] += [{**r, "image_id": j} for r in by.get(i, [])]
    path = folder / "gt.json"
    cats = gt.get("categories", [])
    path.write_text(json.dumps({"images": new_images, "annotations": new_anns, "categories": cats}))
    g = load_ground_truth(path)
    instances = max(1, sum(not a.get("iscrowd", 0) for a in new_anns))
    out = []
    for rows in dets:
        d = Detections.from_records(rows, "<bootstrap>")
        out.append(
            (CocoEvaluator(g, d).evaluate(d.scores).map, len(found_instances(g, d)) / instances)
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--configs", nargs=2, required=True, choices=list(CONFIGS))
    parser.add_argument("--draws", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", help="detector weights: a shipped name or a file")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--threads", type=int, default=1, help="for detections not yet made")
    _harness.add_json_option(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gt = read_json(str(args.bench / args.split / "gt.json"))
    tops = []
    for name in args.configs:
        records, _ = detections(args.bench, args.split, name, None, args.weights, args.precision)
        by: dict = {}
        for r in best(records, 100).to_records():
            by.setdefault(r["image_id"], []).append({k: v for k, v in r.items() if k != "id"})
        tops.append(by)
    ids = [im["id"] for im in gt["images"]]
    anns: dict = {}
    for a in gt["annotations"]:
        anns.setdefault(a["image_id"], []).append(a)
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        whole = _measure(gt, anns, tops, ids, Path(tmp))
        draws = [
            _measure(gt, anns, tops, list(rng.choice(ids, len(ids), replace=True)), Path(tmp))
            for _ in range(args.draws)
        ]
    a, b = args.configs
    result = {"bench": args.bench.name, "split": args.split, "photos": len(ids), "a": a, "b": b}
    print(f"{args.bench.name} {args.split}, {len(ids)} photos, {args.draws} draws:")
    for col, measure in enumerate(("map50", "found@100")):
        diff = np.array([d[1][col] - d[0][col] for d in draws])
        lo, hi = np.percentile(diff, [2.5, 97.5])
        row = {
            "a": whole[0][col],
            "b": whole[1][col],
            "b_minus_a": whole[1][col] - whole[0][col],
            "interval_95": [float(lo), float(hi)],
            "share_b_ahead": float(np.mean(diff > 0)),
        }
        result[measure] = row
        print(
            f"  {measure}: {a} {row['a']:.3f}, {b} {row['b']:.3f}, {b} - {a} {row['b_minus_a']:+.3f}"
            f" (95 % interval {lo:+.3f} .. {hi:+.3f}; {b} ahead in {row['share_b_ahead']:.0%})"
        )
    _harness.write_results("detector_bootstrap", vars(args), result, args.json)


if __name__ == "__main__":
    main()
