"""Per-test AUROC of true against false detections, FlowVerify (each rigidity estimator) and SIFTVerify.

    python benchmarks/verify_auroc.py [--pairs 150] [--weights flowmatchnet-s1]

Until the built-in benchmark exists, the pairs are stage-1 validation pairs (real photos never
used in training, random homographies): a true detection is a crop with its own template and the
object's box; a false one is the same crop and box with another pair's template (a wrong object).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.auroc import auroc
from flowverify.match.api import FlowMatchNet
from flowverify.match.baselines import SiftMatcher
from flowverify.match.training.stage1_data import Stage1Pairs
from flowverify.verify.flow_tests import flow_scores
from flowverify.verify.rigidity import METHODS
from flowverify.verify.verifier import SIFT_MATCH_NORMALISER

HERE = Path(__file__).resolve().parents[1]


def _box(sample) -> tuple:
    ys, xs = np.nonzero(sample["valid"])
    p = sample["flow"][ys, xs]
    lo, hi = p.min(0), p.max(0)
    return (float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=150)
    parser.add_argument("--weights", default="flowmatchnet-s1")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--data",
        default=os.environ.get("FLOWVERIFY_SHARED_DATA", str(HERE.parent / "shared" / "data")),
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pairs = Stage1Pairs(f"{args.data}/coco128", f"{args.data}/bsds500", "val", seed=1)
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    sift = SiftMatcher()
    samples = [pairs.sample(i) for i in range(args.pairs)]
    scores: dict[str, dict[str, list]] = {"true": {}, "false": {}}
    t0 = time.perf_counter()
    for i, s in enumerate(samples):
        if s["valid"].sum() < 50:
            continue
        box = _box(s)
        other = samples[(i + 1) % len(samples)]
        crop_desc = sift.describe(s["crop"])
        for label, t in (("true", s), ("false", other)):
            m = net.match(t["template"], t["mask"], s["crop"])
            row = scores[label]
            for method in METHODS:
                vals, _ = flow_scores(
                    t["template"], s["crop"], m.template_xy, m.crop_xy, box, method
                )
                row.setdefault(f"FRigid[{method}]", []).append(vals["FRigid"])
                if method == "plain":
                    for k in ("FColor", "FPrec", "FRec"):
                        row.setdefault(k, []).append(vals[k])
            _, b = sift.match(sift.describe(t["template"], t["mask"]), crop_desc)
            inside = (
                (b[:, 0] >= box[0])
                & (b[:, 0] <= box[0] + box[2])
                & (b[:, 1] >= box[1])
                & (b[:, 1] <= box[1] + box[3])
            )
            row.setdefault("SMatches", []).append(min(len(b) / SIFT_MATCH_NORMALISER, 1.0))
            row.setdefault("SPrecision", []).append(float(inside.mean()) if len(b) else 0.0)
    n = len(scores["true"]["FColor"])
    print(
        f"{n} true and {n} false detections from stage-1 validation pairs ({time.perf_counter() - t0:.0f} s)"
    )
    print("| test | AUROC | mean (true) | mean (false) |")
    print("|---|---|---|---|")
    for k in scores["true"]:
        pos, neg = np.array(scores["true"][k]), np.array(scores["false"][k])
        print(f"| {k} | {auroc(pos, neg):.3f} | {pos.mean():.3f} | {neg.mean():.3f} |")


if __name__ == "__main__":
    main()
