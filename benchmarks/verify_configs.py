"""Verification settings side by side: what each costs per detection and what it changes.

    python benchmarks/verify_configs.py --bench B --dets D [--split val] [--top-k 10]
        [--images N] [--threads 2] --configs NAME=JSON [NAME=JSON ...] [--json FILE]

Each ``--configs`` entry is a named layer of verify settings over the shipped default
(``shipped={}`` is the default itself; ``fast={"rival_refine_top_k": 0, "rival_top_k": 5}``).
Every configuration gets its own verifier, and all of them run interleaved image by image in
one process on the split's detector output (``--dets``, COCO results, the ``--top-k`` best per
image), an image's detections verified together as ``flowverify verify`` does, so that the
machine's load falls on each alike. Printed per configuration:

* ms per detection (the verify calls only);
* mAP and max precision of the verification's ranking (``flowverify evaluate``'s evaluator);
* the detections accepted, the share of them right and the share of the right ones accepted;
* against the first configuration: the verdicts that differ and the largest probability change.

Writes nothing unless ``--json FILE`` (the figures).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from _harness import named_layer
from flowverify.evaluate.coco_eval import CocoEvaluator
from flowverify.evaluate.search import accepted
from flowverify.experiments.stages import load_split_objects
from flowverify.formats.coco import load_detections, load_ground_truth
from flowverify.io import read_image
from flowverify.verify.batch import image_paths_from_coco, verification_scores
from flowverify.verify.config import VerifyConfig
from flowverify.verify.verifier import Verifier


def best_per_image(dets, k: int | None):
    """The ``k`` highest-scored detections of each image (all with None), in file order."""
    if k is None:
        return dets
    keep = []
    for _, idx in dets.by_image().items():
        idx = np.asarray(idx)
        keep += sorted(idx[np.argsort(-dets.scores[idx], kind="stable")[:k]].tolist())
    return dets.select(np.array(sorted(keep), dtype=int))


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    bench = args.bench
    gt = load_ground_truth(bench / args.split / "gt.json")
    dets = best_per_image(load_detections(str(args.dets), gt), args.top_k)
    files = image_paths_from_coco(gt.dataset, bench)
    groups = list(dets.by_image().items())[: args.images]
    dets = dets.select(np.array([i for _, idx in groups for i in idx], dtype=int))
    objects = load_split_objects(bench, args.split)
    shipped = VerifyConfig.shipped()
    verifiers = {}
    for name, layer in args.configs:
        v = Verifier(objects, config=VerifyConfig.from_dict(layer, shipped))
        v.prepare(objects)
        verifiers[name] = v
    verdicts = {k: [None] * len(dets) for k in verifiers}
    seconds = dict.fromkeys(verifiers, 0.0)
    by_image = dets.by_image()
    for j, (image_id, idx) in enumerate(by_image.items()):
        print(f"\rimage {j + 1}/{len(by_image)}", end="", file=sys.stderr)
        image = read_image(files[image_id])
        mine = dets.select(idx)
        for k, v in verifiers.items():
            t = time.perf_counter()
            found = v.verify(image, mine)
            seconds[k] += time.perf_counter() - t
            for i, x in zip(idx, found, strict=True):
                verdicts[k][i] = x
    print(file=sys.stderr)
    evaluator = CocoEvaluator(gt, dets)
    first = args.configs[0][0]
    p0 = np.array([x.probability or 0.0 for x in verdicts[first]])
    passed0 = np.array([x.passed for x in verdicts[first]])
    rows = []
    for (name, layer), (k, found) in zip(args.configs, verdicts.items(), strict=True):
        r = evaluator.evaluate(verification_scores(dets, found))
        passed = np.array([x.passed for x in found])
        p = np.array([x.probability or 0.0 for x in found])
        a = accepted(evaluator, passed)
        rows.append(
            {
                "config": name,
                "layer": layer,
                "ms_per_detection": 1000 * seconds[k] / max(len(dets), 1),
                "map": r.map,
                "max_precision": r.max_precision,
                "accepted": a.accepted,
                "right_among_accepted": a.precision,
                "right_accepted": a.recall,
                "verdicts_differ": int((passed != passed0).sum()),
                "max_probability_change": float(np.abs(p - p0).max()) if len(p) else 0.0,
            }
        )
    return {
        "bench": str(bench),
        "split": args.split,
        "top_k": args.top_k,
        "detections": len(dets),
        "images": len(by_image),
        "threads": args.threads,
        "rows": rows,
    }


def report(res: dict) -> None:
    print(
        f"\n{res['bench']} {res['split']}: {res['detections']} detections on {res['images']} "
        f"images (top {res['top_k']}), {res['threads']} thread(s), one process, interleaved\n"
    )
    print(
        "| config | ms per detection | mAP | max precision | accepted | right | right accepted "
        "| verdicts differ | largest probability change |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        right = "-" if r["right_among_accepted"] is None else f"{r['right_among_accepted']:.3f}"
        recall = "-" if r["right_accepted"] is None else f"{r['right_accepted']:.3f}"
        print(
            f"| {r['config']} | {r['ms_per_detection']:.1f} | {r['map']:.3f} | "
            f"{r['max_precision']:.3f} | {r['accepted']} | {right} | {recall} | "
            f"{r['verdicts_differ']} | {r['max_probability_change']:.4f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--dets", type=Path, required=True, help="COCO results on the split")
    parser.add_argument("--split", default="val")
    parser.add_argument("--top-k", type=int, default=None, help="the best K per image")
    parser.add_argument("--configs", type=named_layer, nargs="+", required=True)
    parser.add_argument("--images", type=int, default=None, help="the first N images")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    res = run(args)
    report(res)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
