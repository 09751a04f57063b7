"""Why verification fails on real objects: every test's scores for right and wrong labels.

    python benchmarks/studies/verify_diagnose.py --bench demo/bench/eth80-small --split val \
        [--weights flowmatchnet-s1] [--images 40] [--json OUT.json]

Probes (``scenes/probes.py``): each ground-truth box labelled with its object ("true"), a
look-alike, an object of another category, and background boxes. For each probe and template
viewpoint the paper's tests, the appearance tests (``verify/appearance.py``), FlowMatchNet's mean
confidence and FRigid at other tolerances are computed on the same correspondences; a test's
probe score is its best viewpoint (max). Prints per test the AUROC of true against each wrong
kind, and the median (10th-90th percentile) per kind: how the flow looks on a wrong object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.auroc import auroc
from flowverify.formats.templates import load_templates
from flowverify.io import read_image
from flowverify.scenes.probes import KINDS, make_probes
from flowverify.verify.appearance import feature_score, texture_score
from flowverify.verify.checks import ViewInputs, all_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.crop import CropError, square_crop
from flowverify.verify.objects import load_objects
from flowverify.verify.rigidity import rigidity
from flowverify.verify.verifier import Verifier

PAPER = VerifyConfig()


def viewpoint_scores(obj, i, crop, frame, m) -> dict[str, float]:
    s = {}
    for t, c in all_checks().items():
        if not c.paper or "dense" not in c.needs:  # the paper's flow tests
            continue
        r = c.score(ViewInputs(obj.images[i], crop, frame.box_in_crop, PAPER, m))
        s[t] = r[0] if isinstance(r, tuple) else r
    scale = crop.shape[0] / 256
    for tol in (1.0, 8.0):
        s[f"FRigid@{tol:g}px"] = rigidity(m.template_xy, m.crop_xy, "plain", tol * scale).score
    conf = m.confidence > 0.5
    s["FRigid-confident"] = (
        rigidity(m.template_xy[conf], m.crop_xy[conf], "plain", 2 * scale).score * conf.mean()
        if conf.sum() >= 8
        else 0.0
    )
    s["FConf"] = float(m.confidence.mean())
    for stride in (4, 8, 16):
        s[f"FFeat/{stride}"] = feature_score(m.head.features, stride)
    s["FTex"] = texture_score(obj.images[i], crop, m.template_xy, m.crop_xy)
    if m.head is not None and m.head.same is not None:
        s["FSame"] = float(m.head.same.mean())
    return s


def collect(bench: Path, split: str, weights: str, images: int | None, refine_top_k: int | None):
    gt = json.loads((bench / split / "gt.json").read_text())
    if images:
        keep = {im["id"] for im in gt["images"][:images]}
        gt = {
            **gt,
            "images": gt["images"][:images],
            "annotations": [a for a in gt["annotations"] if a["image_id"] in keep],
        }
    objs = json.loads((bench / f"objects_{split}.json").read_text())
    cats = {
        o["category_id"]: str(o.get("family", o["category_name"].rstrip("0123456789")))
        for o in objs
    }
    probes = make_probes(gt, cats, seed=0)
    objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench)
    config = VerifyConfig(refine_top_k=refine_top_k)
    verifier = Verifier(objects, "flowmatchnet", config, weights=weights, all_scores=True)
    files = {im["id"]: bench / im["file_name"] for im in gt["images"]}
    rows = []
    by_image: dict = {}
    for p in probes:
        by_image.setdefault(p["image_id"], []).append(p)
    for img, ps in by_image.items():
        image = read_image(files[img])
        for p in ps:
            try:
                crop, frame = square_crop(image, p["bbox"])
            except CropError:
                continue
            cat = p["category_id"]
            matches = verifier.backend.match(verifier._templates(cat), crop)
            per_vp = [
                viewpoint_scores(objects[cat], i, crop, frame, m) for i, m in enumerate(matches)
            ]
            rows.append(
                {"kind": p["probe"], "scores": {k: [v[k] for v in per_vp] for k in per_vp[0]}}
            )
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    tests = list(rows[0]["scores"])
    out = []
    for test in tests:
        best = {
            k: np.array([max(r["scores"][test]) for r in rows if r["kind"] == k]) for k in KINDS
        }
        entry = {"test": test}
        for k in KINDS[1:]:
            entry[f"auroc_{k}"] = auroc(best["true"], best[k]) if len(best[k]) else None
        for k in KINDS:
            if len(best[k]):
                q = np.percentile(best[k], [10, 50, 90])
                entry[f"q_{k}"] = [float(x) for x in q]
        out.append(entry)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--weights", default="flowmatchnet-s2c")
    parser.add_argument("--images", type=int, default=None)
    parser.add_argument("--refine-top-k", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="write per-probe scores here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    rows = collect(args.bench, args.split, args.weights, args.images, args.refine_top_k)
    counts = {k: sum(r["kind"] == k for r in rows) for k in KINDS}
    print(f"{args.bench.name}/{args.split}, {args.weights}: probes {counts}")
    print(
        "| test | AUROC vs look-alike | vs other | vs background | median (10-90 %): true | look-alike | other | background |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for e in summarise(rows):
        au = [
            f"{e[f'auroc_{k}']:.3f}" if e.get(f"auroc_{k}") is not None else "-" for k in KINDS[1:]
        ]
        qs = [
            f"{e[f'q_{k}'][1]:.2f} ({e[f'q_{k}'][0]:.2f}-{e[f'q_{k}'][2]:.2f})"
            if f"q_{k}" in e
            else "-"
            for k in KINDS
        ]
        print(f"| {e['test']} | {' | '.join(au)} | {' | '.join(qs)} |")
    print(f"<!-- {time.perf_counter() - t0:.0f} s -->")
    if args.json:
        args.json.write_text(json.dumps(rows))


if __name__ == "__main__":
    main()
