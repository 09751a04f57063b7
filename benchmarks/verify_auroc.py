"""Per-test AUROC of right against wrong object labels: FlowVerify (each rigidity estimator) and SIFTVerify.

    python benchmarks/verify_auroc.py --bench BENCH_DIR [--split val] [--viewpoints 8]

BENCH_DIR comes from ``flowverify bench generate --family eth80``. Probes (``scenes/probes.py``):
every visible object's box labelled with the true object, a look-alike (another instance of the
same category) and an object of another category, plus background boxes. AUROC of each test's
best-viewpoint score (max over viewpoints) for "true" against each wrong kind.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.auroc import auroc
from flowverify.formats.coco import Detections
from flowverify.formats.templates import load_templates
from flowverify.io import read_image
from flowverify.scenes.probes import KINDS, make_probes
from flowverify.verify.checks import ViewInputs, check
from flowverify.verify.config import VerifyConfig
from flowverify.verify.objects import load_objects
from flowverify.verify.rigidity import METHODS
from flowverify.verify.verifier import Verifier


def run(
    bench: Path,
    split: str,
    matcher: str,
    config: VerifyConfig,
    viewpoints: int | None,
    probes: list,
    gt: dict,
    weights: str | None = None,
    guided: bool = False,
) -> dict:
    """Best-viewpoint scores by probe kind and test; ``guided``: FRigid also with the guided
    RANSAC (``FRigid guided``), from the same network pass as the configured one."""
    objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench, viewpoints)
    verifier = Verifier(objects, matcher, config, weights=weights, all_scores=True)
    calls: list = []
    if guided:
        guided_conf = VerifyConfig.from_dict({"checks": {"FRigid": {"sample": "guided"}}}, config)
        match, other = verifier.backend.match, guided_conf.check_settings("FRigid")

        def match_and_guided(prepared, crop):
            ms = match(prepared, crop)
            views = [ViewInputs(None, crop, None, other, config.seed, m) for m in ms]
            rig = check("FRigid").many(views)
            calls.append([s for s, _ in rig])
            return ms

        verifier.backend.match = match_and_guided
    files = {im["id"]: bench / im["file_name"] for im in gt["images"]}
    scores: dict[str, dict[str, list]] = {k: {} for k in KINDS}
    by_image: dict = {}
    for p in probes:
        by_image.setdefault(p["image_id"], []).append(p)
    for img, ps in by_image.items():
        calls.clear()
        verdicts = verifier.verify(read_image(files[img]), Detections.from_records(ps))
        matched = iter(calls)  # one call per verdict that got scores
        for p, v in zip(ps, verdicts, strict=True):
            if guided and v.scores["FRigid"]:
                scores[p["probe"]].setdefault("FRigid guided", []).append(max(next(matched)))
            for test, vals in v.scores.items():
                if test != "SimObj" and vals:
                    scores[p["probe"]].setdefault(test, []).append(max(vals))
            scores[p["probe"]].setdefault("passed", []).append(float(v.passed))
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--viewpoints", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--images", type=int, default=None, help="use the first N scenes of the split"
    )
    parser.add_argument(
        "--refine-top-k",
        type=int,
        default=None,
        help="FlowMatchNet: refine only the k best viewpoints",
    )
    parser.add_argument(
        "--rigidity", nargs="*", default=list(METHODS), help="rigidity estimators to compare"
    )
    parser.add_argument("--no-sift", action="store_true")
    parser.add_argument(
        "--guided",
        action="store_true",
        help="plain FRigid: also the guided RANSAC (checks.FRigid.sample guided), same network pass",
    )
    parser.add_argument(
        "--weights", default="flowmatchnet-s1", help="FlowMatchNet weights (name or file)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gt = json.loads((args.bench / args.split / "gt.json").read_text())
    if args.images:
        keep = {im["id"] for im in gt["images"][: args.images]}
        gt = {
            **gt,
            "images": gt["images"][: args.images],
            "annotations": [a for a in gt["annotations"] if a["image_id"] in keep],
        }
    objs = json.loads((args.bench / f"objects_{args.split}.json").read_text())
    # look-alikes: the same family (synthetic) or the same category (eth80)
    cats = {
        o["category_id"]: str(o.get("family", o["category_name"].rstrip("0123456789")))
        for o in objs
    }
    probes = make_probes(gt, cats, seed=0)
    counts = {k: sum(p["probe"] == k for p in probes) for k in KINDS}
    print(f"{args.bench.name}/{args.split}: probes {counts}")
    print("| matcher | test | AUROC vs lookalike | vs other | vs background | mean (true) |")
    print("|---|---|---|---|---|---|")
    setups = [] if args.no_sift else [("sift", "sift", VerifyConfig(), None)]
    setups += [
        (
            f"flowmatchnet, FRigid {m}",
            "flowmatchnet",
            VerifyConfig(checks={"FRigid": {"method": m}}, refine_top_k=args.refine_top_k),
            args.weights,
        )
        for m in args.rigidity
    ]
    torch.set_num_threads(args.threads)
    for label, matcher, config, weights in setups:
        t0 = time.perf_counter()
        guided = args.guided and label.endswith("plain")
        s = run(
            args.bench, args.split, matcher, config, args.viewpoints, probes, gt, weights, guided
        )
        tests = [
            t
            for t in s["true"]
            if not (
                label.startswith("flowmatchnet, FRigid")
                and t not in ("FRigid", "FRigid guided", "passed")
                and not label.endswith("plain")
            )
        ]
        for test in tests:
            pos = np.array(s["true"][test])
            cells = [
                f"{auroc(pos, np.array(s[k][test])):.3f}" if s[k].get(test) else "-"
                for k in ("lookalike", "other", "background")
            ]
            print(f"| {label} | {test} | {' | '.join(cells)} | {pos.mean():.3f} |")
        print(f"<!-- {label}: {time.perf_counter() - t0:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
