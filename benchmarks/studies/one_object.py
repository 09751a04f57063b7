"""What the shipped default accepts when one object is enrolled (the README's quickstart), against
every object of the split enrolled together, on the same scenes.

    python benchmarks/studies/one_object.py --bench DIR [--split val] [--images 30] [--top-k 10] [--jobs 2]

DIR from ``flowverify bench generate``. For each object of the split: the detector searches for it
alone (``Detector.detect(..., object_ids=[it])``, top k per image) and a verifier that knows only
it (no rivals: its FRival is its FSame alone) verifies its boxes; then every object enrolled, as
the demo runs. Per object: its AP, the detections accepted, the share of them right and of its
right boxes accepted; and the totals of both settings. Verified records are written under
DIR/SPLIT/one_object/ and reused.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from flowverify.detect.api import Detector
from flowverify.detect.batch import detect_images
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import accepted
from flowverify.formats import load_ground_truth, load_templates
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.coco import Detections
from flowverify.verify.batch import image_paths_from_coco, verified_records, verify_detections
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier


def _verified(path: Path, detector, objects: dict, cats, images, bench, jobs) -> list[dict]:
    """The verified top k of ``cats`` (``objects`` enrolled in the verifier), written once."""
    if not path.exists():
        records, skipped, _ = detect_images(detector, images, bench, False, cats)
        if skipped:
            raise SystemExit(f"unreadable scenes: {skipped[:3]}")
        dets = Detections.from_records(records, path.name)
        paths = image_paths_from_coco({"images": images}, bench)
        verdicts, skipped = verify_detections(Verifier(objects), dets, paths, jobs, False)
        if skipped:
            raise SystemExit(f"unverified scenes: {skipped[:3]}")
        write_json_atomic(path, verified_records(dets, verdicts))
    return read_json(path)


def _figures(gt_json: dict, cats: set, verified: list[dict], path: Path) -> tuple:
    """mAP, accepted, right among accepted (None: none accepted), right ones accepted, and the
    number right, on the ground truth of ``cats`` (mAP and right ones accepted None where these
    scenes hold none of them: every accepted detection is then wrong)."""
    passed = np.array([r["passed"] for r in verified], dtype=bool)
    if not any(a["category_id"] in cats for a in gt_json["annotations"]):
        n = int(passed.sum())
        return None, n, 0.0 if n else None, None, 0
    sub = {
        **gt_json,
        "categories": [c for c in gt_json["categories"] if c["id"] in cats],
        "annotations": [a for a in gt_json["annotations"] if a["category_id"] in cats],
    }
    write_json_atomic(path, sub)
    ev = CocoEvaluator(load_ground_truth(path), Detections.from_records(verified, path.name))
    a = accepted(ev, passed)
    right = round((a.precision or 0) * a.accepted)
    return ev.evaluate().map, a.accepted, a.precision, a.recall, right


def _row(name: str, figures: tuple) -> str:
    m, n, precision, recall, _ = figures
    cells = ["-" if v is None else f"{v:.3f}" for v in (m, precision, recall)]
    return f"| {name} | {cells[0]} | {n} | {cells[1]} | {cells[2]} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--images", type=int, default=30, help="the first N scenes")
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    bench, split = args.bench, args.split
    gt_json = read_json(bench / split / "gt.json")
    images = gt_json["images"][: args.images]
    ids = {im["id"] for im in images}
    gt_json = {
        **gt_json,
        "images": images,
        "annotations": [a for a in gt_json["annotations"] if a["image_id"] in ids],
    }
    templates = load_templates(bench / f"objects_{split}.json")
    objects = load_objects(templates, bench)
    out = bench / split / "one_object"
    out.mkdir(exist_ok=True)
    tag = f"top{args.top_k}_{len(images)}"
    detector = Detector.from_pretrained(top_k=args.top_k)
    detector.enroll(objects)
    print(f"{bench.name} {split}, the first {len(images)} scenes, top {args.top_k} per image")
    print("| enrolled | AP (mAP) | accepted | right among accepted | right ones accepted |")
    print("|---|---|---|---|---|")
    totals = [0, 0]
    for t in templates:
        cat = t.category_id
        verified = _verified(
            out / f"verified_{cat}_{tag}.json",
            detector,
            {cat: objects[cat]},
            [cat],
            images,
            bench,
            args.jobs,
        )
        figures = _figures(gt_json, {cat}, verified, out / f"gt_{cat}_{tag}.json")
        totals[0] += figures[1]
        totals[1] += figures[4]
        print(_row(f"{t.category_name} alone", figures))
    cats = [t.category_id for t in templates]
    verified = _verified(
        out / f"verified_all_{tag}.json", detector, objects, cats, images, bench, args.jobs
    )
    every = _figures(gt_json, set(cats), verified, out / f"gt_all_{tag}.json")
    print(_row(f"all {len(cats)} together", every))
    share = totals[1] / totals[0] if totals[0] else float("nan")
    print(
        f"one at a time: {totals[0]} accepted, {totals[1]} right ({share:.3f}); all together: "
        f"{every[1]} accepted, {every[4]} right ({(every[2] or 0):.3f})"
    )


if __name__ == "__main__":
    main()
