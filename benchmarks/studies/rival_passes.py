"""The rivals' passes: what refining fewer of each rival's viewpoints saves and costs.

    python benchmarks/studies/rival_passes.py --bench B --dets D [--split val] [--refine 3 1 0]
        [--images N] [--threads 1]

The shipped verification probability reads FRival, which matches the crop against both rivals'
15 viewpoints too: three network passes per detection, each refining its 3 most confident
viewpoints (``refine_top_k``). For each ``--refine`` value (``VerifyConfig.rival_refine_top_k``:
how many of a rival's viewpoints its pass refines; 0: none, the coarse level), one verifier with
the shipped settings otherwise, all run interleaved image by image in one process on the
split's detector output (``--dets``, COCO results; an image's detections verified together, as
``flowverify verify`` does):

* ms per detection (the verify calls; one thread unless ``--threads``);
* mAP and max precision of the probability's ranking (the evaluator of ``flowverify evaluate``);
* the detections accepted, the share of them right and the share of the right ones accepted;
* against the first setting: the verdicts that differ and the largest change of a probability.

Writes nothing; ``--json FILE`` keeps the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.coco_eval import CocoEvaluator
from flowverify.evaluate.search import accepted
from flowverify.experiments.stages import load_split_objects
from flowverify.formats.coco import load_detections, load_ground_truth
from flowverify.io import read_image
from flowverify.verify.batch import image_paths_from_coco
from flowverify.verify.config import VerifyConfig
from flowverify.verify.verifier import Verifier


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    bench = args.bench
    gt = load_ground_truth(bench / args.split / "gt.json")
    dets = load_detections(args.dets, gt)
    files = image_paths_from_coco(gt.dataset, bench)
    groups = list(dets.by_image().items())[: args.images]
    keep = np.array([i for _, idx in groups for i in idx], dtype=int)
    dets = dets.select(keep)
    objects = load_split_objects(bench, args.split)
    shipped = VerifyConfig.shipped()
    verifiers = {}
    for k in args.refine:
        v = Verifier(objects, config=VerifyConfig.from_dict({"rival_refine_top_k": k}, shipped))
        v.prepare(objects)
        verifiers[k] = v
    prob = {k: np.zeros(len(dets)) for k in verifiers}
    passed = {k: np.zeros(len(dets), bool) for k in verifiers}
    seconds = dict.fromkeys(verifiers, 0.0)
    for j, (image_id, idx) in enumerate(dets.by_image().items()):
        print(f"\rimage {j + 1}/{len(groups)}", end="", file=sys.stderr)
        image = read_image(files[image_id])
        mine = dets.select(idx)
        for k, v in verifiers.items():
            t = time.perf_counter()
            verdicts = v.verify(image, mine)
            seconds[k] += time.perf_counter() - t
            prob[k][idx] = [x.probability or 0.0 for x in verdicts]
            passed[k][idx] = [x.passed for x in verdicts]
    print(file=sys.stderr)
    evaluator = CocoEvaluator(gt, dets)
    first = args.refine[0]
    rows = []
    for k in verifiers:
        r = evaluator.evaluate(prob[k])
        a = accepted(evaluator, passed[k])
        rows.append(
            {
                "rival_refine_top_k": k,
                "ms_per_detection": 1000 * seconds[k] / len(dets),
                "map": r.map,
                "max_precision": r.max_precision,
                "accepted": a.accepted,
                "right_among_accepted": a.precision,
                "right_accepted": a.recall,
                "verdicts_differ": int((passed[k] != passed[first]).sum()),
                "max_probability_change": float(np.abs(prob[k] - prob[first]).max()),
            }
        )
    return {"bench": str(bench), "split": args.split, "detections": len(dets), "rows": rows}


def report(res: dict) -> None:
    print(
        f"\n{res['bench']} {res['split']}: {res['detections']} detections, one process, "
        "interleaved\n"
    )
    print(
        "| rival_refine_top_k | ms per detection | mAP | max precision | accepted | right | "
        "right accepted | verdicts differ | largest probability change |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        right = "-" if r["right_among_accepted"] is None else f"{r['right_among_accepted']:.3f}"
        recall = "-" if r["right_accepted"] is None else f"{r['right_accepted']:.3f}"
        print(
            f"| {r['rival_refine_top_k']} | {r['ms_per_detection']:.1f} | {r['map']:.3f} | "
            f"{r['max_precision']:.3f} | {r['accepted']} | {right} | {recall} | "
            f"{r['verdicts_differ']} | {r['max_probability_change']:.4f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--dets", type=Path, required=True, help="COCO results on the split")
    parser.add_argument("--split", default="val")
    parser.add_argument("--refine", type=int, nargs="+", default=[3, 1, 0])
    parser.add_argument("--images", type=int, default=None, help="the first N images")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    res = run(args)
    report(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
