"""The detector's scores calibrated per object over a split (``detect --calibrate-scores``) against
its raw scores: mAP, max precision, the most frequent object's share of the top k, the objects
with AP < 0.2; and the same with one object made "hot" (its logits raised by ``--hot``, as an
object that scores high in every image), averaged over the objects made hot in turn.

    python benchmarks/studies/detector_calibration.py --bench DIR [DIR ...] [--split val] [--top-k 10]
        [--weights detector-s1] [--hot 3] [--threads 1] [--verify] [--jobs 2]

DIR from ``flowverify bench generate``. The detector keeps every object's own top k per image
(``detector_cut(k, True)``), written once to DIR/SPLIT/detector_calibration/ and reused; the raw
rows cut each image to its k best raw scores, the calibrated rows use ``calibrated_top_k``.
With ``--verify``, the shipped verifier (its default, verdict mode) also verifies the raw and the
calibrated top k, and both with the split's first object raised by ``--hot``; its results
(``verified.json``'s records) are written there too and reused.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from flowverify.detect.calibration import calibrated_top_k, detector_cut, logit
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import accepted
from flowverify.experiments.results import LOW_AP
from flowverify.experiments.stages import load_split_objects
from flowverify.formats import load_ground_truth
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.coco import Detections


def _uncut(bench: Path, split: str, args) -> list[dict]:
    out = bench / split / "detector_calibration"
    path = out / f"per_object_{Path(args.weights).stem}_top{args.top_k}.json"
    if not path.exists():
        from flowverify.detect.api import Detector
        from flowverify.detect.batch import detect_images

        detector = Detector.from_pretrained(args.weights, **detector_cut(args.top_k, True))
        detector.enroll(load_split_objects(bench, split))
        images = read_json(bench / split / "gt.json")["images"]
        records, skipped, sec = detect_images(detector, images, bench)
        if skipped:
            raise SystemExit(f"unreadable scenes: {skipped[:3]}")
        print(f"  detector: {sec * 1000:.0f} ms per image")
        out.mkdir(exist_ok=True)
        write_json_atomic(path, records)
    return read_json(path)


def _raw_top_k(records: list[dict], top_k: int) -> list[dict]:
    by_image: dict = {}
    for r in records:
        by_image.setdefault(r["image_id"], []).append(r)
    return [
        r for kept in by_image.values() for r in sorted(kept, key=lambda r: -r["score"])[:top_k]
    ]


def _figures(gt, cut: list[dict], hot: int | None = None) -> tuple[float, ...]:
    """mAP, max precision, the share of the top k of ``hot`` (None: of the most frequent object),
    the number of objects with AP < LOW_AP and the number of objects."""
    ev = CocoEvaluator(gt, Detections.from_records(cut, "<top k>")).evaluate()
    counts = Counter(r["category_id"] for r in cut)
    top = counts[hot] if hot is not None else counts.most_common(1)[0][1]
    low = sum(row["ap"] < LOW_AP for row in ev.per_class.values())
    return ev.map, ev.max_precision, top / max(len(cut), 1), low, len(ev.per_class)


def _raised(records: list[dict], cat: int, delta: float) -> list[dict]:
    """``records`` with object ``cat``'s logits raised by ``delta``."""
    out = []
    for r in records:
        if r["category_id"] == cat:
            r = {**r, "score": float(1 / (1 + np.exp(-(logit(np.array(r["score"])) + delta))))}
        out.append(r)
    return out


def _verified(bench: Path, split: str, gt, cut: list[dict], name: str, args) -> tuple:
    """The shipped verifier's results on the top k ``cut``: mAP and max precision re-ranked,
    and the accepted detections, the share of them right and of the right ones accepted."""
    from flowverify.verify.batch import image_paths_from_coco, verified_records, verify_detections
    from flowverify.verify.verifier import Verifier

    tag = f"{Path(args.weights).stem}_top{args.top_k}_hot{args.hot:g}"
    path = bench / split / "detector_calibration" / f"verified_{name}_{tag}.json"
    if not path.exists():
        dets = Detections.from_records(cut, name)
        images = {"images": read_json(bench / split / "gt.json")["images"]}
        verifier = Verifier(load_split_objects(bench, split))
        verdicts, skipped = verify_detections(
            verifier, dets, image_paths_from_coco(images, bench), jobs=args.jobs
        )
        if skipped:
            raise SystemExit(f"unverified scenes: {skipped[:3]}")
        write_json_atomic(path, verified_records(dets, verdicts))
    verified = read_json(path)
    ev = CocoEvaluator(gt, Detections.from_records(verified, name))
    got = ev.evaluate()
    a = accepted(ev, np.array([r["passed"] for r in verified]))
    return got.map, got.max_precision, a.accepted, a.precision, a.recall


def _verified_table(bench: Path, gt, records: list[dict], images: list, cuts: dict, args) -> None:
    """The verified ``cuts`` (raw, calibrated), and both with the first object raised."""
    hot = min(r["category_id"] for r in records)
    raised = _raised(records, hot, args.hot)
    cuts = {
        **cuts,
        f"object {hot} +{args.hot:g} logits, raw": _raw_top_k(raised, args.top_k),
        f"object {hot} +{args.hot:g} logits, calibrated": calibrated_top_k(
            raised, images, args.top_k
        )[0],
    }
    print(
        f"\nverified (the shipped default):\n| scores | detections: mAP / max precision | object "
        f"{hot}'s share of the top k | verified: mAP / max precision | accepted | right among "
        "accepted | right ones accepted |\n|---|---|---|---|---|---|---|"
    )
    for i, (name, cut) in enumerate(cuts.items()):
        dm, dp, share, *_ = _figures(gt, cut, hot=hot)
        m, p, n, right, recall = _verified(bench, args.split, gt, cut, f"cut{i}", args)
        right = "-" if right is None else f"{right:.3f}"
        print(
            f"| {name} | {dm:.3f} / {dp:.3f} | {share:.3f} | {m:.3f} / {p:.3f} | {n} | {right} "
            f"| {recall:.3f} |"
        )


def report(bench: Path, args) -> None:
    gt_path = bench / args.split / "gt.json"
    gt = load_ground_truth(gt_path)
    images = [im["id"] for im in read_json(gt_path)["images"]]
    records = _uncut(bench, args.split, args)
    print(f"\n{bench.name} {args.split}, {Path(args.weights).stem}, top {args.top_k} per image")
    print(
        "| scores | mAP | max precision | share of the top k (*) | objects with AP < 0.2 |\n"
        "|---|---|---|---|---|"
    )
    cats = sorted({r["category_id"] for r in records})
    cuts = {
        "raw": _raw_top_k(records, args.top_k),
        "calibrated": calibrated_top_k(records, images, args.top_k)[0],
    }
    rows = {name: _figures(gt, cut) for name, cut in cuts.items()}
    for hot_calibrated in (False, True):
        per_object = []
        for cat in cats:
            raised = _raised(records, cat, args.hot)
            if hot_calibrated:
                cut = calibrated_top_k(raised, images, args.top_k)[0]
            else:
                cut = _raw_top_k(raised, args.top_k)
            per_object.append(_figures(gt, cut, hot=cat))
        name = f"one object +{args.hot:g} logits, {'calibrated' if hot_calibrated else 'raw'}"
        rows[name] = tuple(np.mean(per_object, 0))
    for name, (m, p, share, low, n) in rows.items():
        print(f"| {name} | {m:.3f} | {p:.3f} | {share:.3f} | {low:.1f} of {n:.0f} |")
    print("(*) the most frequent object's; in the +logits rows, the raised object's")
    if args.verify:
        _verified_table(bench, gt, records, images, cuts, args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, nargs="+", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument("--weights", default="detector-s1")
    parser.add_argument("--hot", type=float, default=3.0, help="logits added to the hot object")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--verify", action="store_true", help="verify the top k too")
    parser.add_argument("--jobs", type=int, default=2, help="verifying processes")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for bench in args.bench:
        report(bench, args)


if __name__ == "__main__":
    main()
