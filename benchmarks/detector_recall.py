"""The detector's recall: how many instances have a box of their own object among a photo's best
10, 100 and 1000, for named detector configurations, beside its mAP and time.

    python benchmarks/detector_recall.py --bench DIR [DIR ...] [--split val]
        [--configs shipped scene-2x ...] [--objects FILE] [--weights W] [--precision P]
        [--threads 1] [--json OUT]

DIR: a benchmark folder (``bench generate``, ``bench import-bop``; LM-O's is ``bench lmo``'s
``OUT/bench``). An instance (a non-crowd ground-truth box) is *found* at k when one of the
photo's k best detections is of its object at IoU >= 0.5 (``found_instances``, the real-photo
report's measure). mAP@0.5 and the per-object AP are over the photo's best 100 (the report's
cut). Time: wall and CPU seconds per photo of ``detect`` (encoder and heads, one process).
``--objects``: a template list instead of ``DIR/objects_SPLIT.json`` (templates rendered from
meshes, say). ``--weights``: detector weights (a shipped name or a file) instead of the default;
``--precision``: the similarity products' (``Detector``'s setting). Detections are written to
``DIR/SPLIT/detector_recall/CONFIG[-TEMPLATES]-WEIGHTS[-bfloat16].json`` and reused.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import _harness
from flowverify.detect import DEFAULT_WEIGHTS, PRECISIONS
from flowverify.detect.api import Detector
from flowverify.detect.batch import detect_images
from flowverify.detect.model import similarity_name
from flowverify.evaluate import CocoEvaluator
from flowverify.experiments.real_report import found_instances
from flowverify.formats import load_ground_truth, load_templates
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.coco import Detections
from flowverify.verify.objects import load_objects

# the named configurations: Detector settings (scales: fractions of the 960-px scene; rotations:
# each template view also enrolled turned by these angles)
CONFIGS = {
    "shipped": {},
    "scene-1x": {"scales": (1.0,)},
    "scene-1.2x": {"scales": (1.2,)},
    "scene-1.25x": {"scales": (1.25,)},
    "scene-1.3x": {"scales": (1.3,)},
    "scene-1.5x": {"scales": (1.5,)},
    "scene-2x": {"scales": (2.0, 1.0)},
    "scene-2x-only": {"scales": (2.0,)},
    "scene-1x-half": {"scales": (1.0, 0.5)},
    "turned-2": {"rotations": (0, 180)},
    "turned-4": {"rotations": (0, 90, 180, 270)},
}
CUTS = (10, 100, 1000)
WIDE = {"top_k": 1000, "per_object": 1000}  # every box the heads keep, for recall at 1000


def detections(
    bench: Path, split: str, name: str, objects_file: Path | None, weights: str | None, precision
) -> tuple:
    weights = weights or DEFAULT_WEIGHTS  # named in the file, so that another default re-detects
    tags = [name] + ([objects_file.stem] if objects_file else []) + [Path(weights).stem]
    if similarity_name(precision) != "float32":
        tags.append(similarity_name(precision))
    out = bench / split / "detector_recall" / f"{'-'.join(tags)}.json"
    if out.exists():
        saved = read_json(str(out))
        return saved["records"], saved["timing"]
    listed = objects_file or bench / f"objects_{split}.json"
    objects = load_objects(load_templates(listed), listed.parent)
    detector = Detector.from_pretrained(weights, **WIDE, **CONFIGS[name], precision=precision)
    detector.enroll(objects)
    images = read_json(str(bench / split / "gt.json"))["images"]
    c0 = time.process_time()
    records, skipped, wall = detect_images(detector, images, bench, progress=False)
    if skipped:
        raise SystemExit(f"{len(skipped)} photos could not be detected in: {skipped[:2]}")
    timing = {"wall_s": wall, "cpu_s": (time.process_time() - c0) / len(images)}
    write_json_atomic(out, {"records": records, "timing": timing})
    return records, timing


def best(records: list[dict], k: int) -> Detections:
    """The photo's ``k`` best of ``records``."""
    by: dict = {}
    for r in records:
        by.setdefault(r["image_id"], []).append(r)
    cut = [r for rows in by.values() for r in sorted(rows, key=lambda r: -r["score"])[:k]]
    return Detections.from_records(cut, "<detector>")


def measure(
    bench: Path, split: str, name: str, objects_file: Path | None, weights: str | None, precision
) -> dict:
    records, timing = detections(bench, split, name, objects_file, weights, precision)
    gt = load_ground_truth(str(bench / split / "gt.json"))
    instances = sum(not a.get("iscrowd", 0) for a in gt.dataset["annotations"])
    row = {"bench": bench.name, "split": split, "config": name, "instances": instances}
    row["objects"] = str(objects_file) if objects_file else "photos"
    row["weights"] = weights or DEFAULT_WEIGHTS
    row["precision"] = similarity_name(precision)
    for k in CUTS:
        row[f"recall@{k}"] = len(found_instances(gt, best(records, k))) / max(instances, 1)
    top = best(records, 100)
    ev = CocoEvaluator(gt, top).evaluate(top.scores)
    per_object = {int(c): v["ap"] for c, v in ev.per_class.items()}
    row.update(map50=ev.map, max_precision=ev.max_precision, per_object_ap=per_object)
    row["objects_below_0.1"] = sum(v < 0.1 for v in per_object.values())
    return {**row, **timing}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bench", nargs="+", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--objects", type=Path, help="a template list for every bench")
    parser.add_argument("--weights", help="detector weights: a shipped name or a file")
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument("--threads", type=int, default=1)
    _harness.add_json_option(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    print(
        "| bench | config | templates | recall@10 | @100 | @1000 | mAP@0.5 | AP < 0.1 | s / photo |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for bench in args.bench:
        for name in args.configs:
            r = measure(bench, args.split, name, args.objects, args.weights, args.precision)
            rows.append(r)
            print(
                f"| {bench.name} {args.split} | {name} | {Path(r['objects']).parent.name if r['objects'] != 'photos' else 'photos'} | "
                f"{r['recall@10']:.3f} | {r['recall@100']:.3f} | {r['recall@1000']:.3f} | "
                f"{r['map50']:.3f} | {r['objects_below_0.1']} of {len(r['per_object_ap'])} | "
                f"{r['wall_s']:.2f} |",
                flush=True,
            )
    settings = vars(args) | {"configs_defined": {k: CONFIGS[k] for k in args.configs}}
    _harness.write_results("detector_recall", settings, rows, args.json)


if __name__ == "__main__":
    main()
