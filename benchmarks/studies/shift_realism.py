"""Realism check of a benchmark family: the right object's FSame on its own photos and in scenes.

    python benchmarks/studies/shift_realism.py --bench DIR [DIR ...] [--split test] [--images 40]

On real tabletop frames (the verification issue) the shipped head's FSame for the right object
is about 0.9 on the object's own enrolment photos and about 0.2-0.3 in the scenes; a shifted
family counts as realistic when it reproduces that gap. For each benchmark folder:

* **own photos**: each template used as a crop (its mask's box, on white), scored against the
  object's *other* templates (leave one view out); "wrong": the same crop against every other
  object of the split (all its views).
* **scenes**: every ground-truth box of the first ``--images`` scenes (crowd boxes left out,
  except those of a view no template shows, reported as ``unseen_view``), scored against its
  object (right) and against two other objects of the split, one a look-alike when there is one
  (wrong); per shift kind (``shifts`` in the ground truth) the boxes that have it.

FSame: the shipped verification head on FlowMatchNet's points, best viewpoint (as the verifier
scores it). Weights ``--weights`` (default ``flowmatchnet-s2c``, the shipped head's).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from flowverify.formats.templates import load_templates
from flowverify.io import read_image
from flowverify.scenes.family import look_alike_group
from flowverify.scenes.shifts import SHIFTS
from flowverify.verify.appearance import fsame
from flowverify.verify.config import VerifyConfig
from flowverify.verify.crop import square_crop
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier


def _scores(verifier: Verifier, cat: int, crop: np.ndarray, box, skip: int | None = None):
    """FSame of ``crop`` against each of the object's viewpoints (``skip`` left out)."""
    prepared = verifier.prepared([cat])[cat]
    keep = [i for i in range(len(prepared)) if i != skip]
    found = verifier.backend.match([prepared[i] for i in keep], crop, head_only=True)
    return [fsame(None, crop, m, box, verifier.config) for m in found]


def own_photos(verifier: Verifier, wrong_per_crop: int, rng) -> dict[str, list[float]]:
    """Leave-one-view-out FSame of every template used as a crop."""
    out: dict[str, list[float]] = {"right": [], "wrong": []}
    cats = sorted(verifier.objects)
    for cat in cats:
        obj = verifier.objects[cat]
        for i, (image, mask) in enumerate(zip(obj.images, obj.masks, strict=True)):
            ys, xs = np.nonzero(mask)
            box = [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1), float(np.ptp(ys) + 1)]
            crop, frame = square_crop(image, box)
            out["right"].append(max(_scores(verifier, cat, crop, frame.box_in_crop, skip=i)))
            others = [c for c in cats if c != cat]
            for c in rng.choice(others, min(wrong_per_crop, len(others)), replace=False):
                out["wrong"].append(max(_scores(verifier, int(c), crop, frame.box_in_crop)))
    return out


def scenes(verifier: Verifier, bench: Path, split: str, images: int, groups: dict, rng) -> dict:
    """FSame of every ground-truth box, right and wrong, keyed by shift kind (``all``: every
    box that is a target; ``none``: those without a per-object shift)."""
    gt = json.loads((bench / split / "gt.json").read_text())
    keep = gt["images"][:images]
    files = {im["id"]: bench / im["file_name"] for im in keep}
    per_object = [s.name for s in SHIFTS if s.unit == "object" and s.name != "unseen_view"]
    out: dict[str, dict[str, list[float]]] = {}
    cats = sorted(verifier.objects)
    for im in keep:
        anns = [a for a in gt["annotations"] if a["image_id"] == im["id"]]
        if not anns:
            continue
        image = read_image(files[im["id"]])
        for a in anns:
            shifts = a.get("shifts", {})
            if a["iscrowd"] and not ("unseen_view" in shifts and a["visible_fraction"] >= 0.3):
                continue
            crop, frame = square_crop(image, a["bbox"])
            box = frame.box_in_crop
            right = max(_scores(verifier, a["category_id"], crop, box))
            same = [
                c for c in cats if c != a["category_id"] and groups[c] == groups[a["category_id"]]
            ]
            other = [c for c in cats if groups[c] != groups[a["category_id"]]]
            wrong = [int(rng.choice(pool)) for pool in (same, other) if pool]
            wrong_scores = [max(_scores(verifier, c, crop, box)) for c in wrong]
            kinds = ["unseen_view"] if "unseen_view" in shifts else ["all", *shifts]
            if "unseen_view" not in shifts and not any(k in shifts for k in per_object):
                kinds.append("none")
            for k in kinds:
                d = out.setdefault(k, {"right": [], "wrong": []})
                d["right"].append(right)
                d["wrong"] += wrong_scores
    return out


def _row(label: str, d: dict) -> str:
    r, w = np.array(d["right"]), np.array(d["wrong"])
    med_w = f"{np.median(w):.3f}" if len(w) else "-"
    return f"| {label} | {len(r)} | {np.median(r):.3f} | {np.percentile(r, 25):.3f}-{np.percentile(r, 75):.3f} | {med_w} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, nargs="+", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--images", type=int, default=40, help="the first N scenes of the split")
    parser.add_argument("--wrong-per-crop", type=int, default=3)
    parser.add_argument("--weights", default="flowmatchnet-s2c")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for bench in args.bench:
        rng = np.random.default_rng(args.seed)
        entries = json.loads((bench / f"objects_{args.split}.json").read_text())
        groups = {e["category_id"]: look_alike_group(e) for e in entries}
        objects = load_objects(load_templates(bench / f"objects_{args.split}.json"), bench)
        verifier = Verifier(objects, "flowmatchnet", VerifyConfig.shipped(), weights=args.weights)
        summary = json.loads((bench / "summary.json").read_text())
        print(
            f"\n{bench.name} ({summary['family']}, shift {summary.get('shift')}), {args.split} split"
        )
        print("| crops | n right | FSame right median | right 25-75 % | FSame wrong median |")
        print("|---|---|---|---|---|")
        print(
            _row("own photos (leave one view out)", own_photos(verifier, args.wrong_per_crop, rng)),
            flush=True,
        )
        found = scenes(verifier, bench, args.split, args.images, groups, rng)
        order = ["all", "none", *(s.name for s in SHIFTS)]
        for k in sorted(found, key=lambda k: order.index(k) if k in order else len(order)):
            print(_row(f"scenes: {k}", found[k]), flush=True)


if __name__ == "__main__":
    main()
