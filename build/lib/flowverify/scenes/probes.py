"""Detector-free verification probes: boxes with a known right or wrong object label.

For every non-crowd ground-truth box: the true object ("true"), another instance of the same
category ("lookalike", the case that fools SIFT), and an instance of another category ("other");
per image one box on the background ("background"). All scores equal, so the probes measure the
verifier alone. Seeded.
"""

from __future__ import annotations

import numpy as np

from flowverify.geometry import iou_xywh

KINDS = ("true", "lookalike", "other", "background")


def make_probes(gt: dict, categories: dict[int, str], seed: int = 0) -> list[dict]:
    """COCO results with a ``probe`` field; ``categories`` maps object id to its category name."""
    rng = np.random.default_rng(seed)
    by_cat: dict[str, list[int]] = {}
    for oid, cat in categories.items():
        by_cat.setdefault(cat, []).append(oid)
    out = []
    anns_by_image: dict = {}
    for a in gt["annotations"]:
        anns_by_image.setdefault(a["image_id"], []).append(a)
    for img in gt["images"]:
        anns = anns_by_image.get(img["id"], [])
        for a in anns:
            if a.get("iscrowd"):
                continue
            cat = categories[a["category_id"]]
            same = [o for o in by_cat[cat] if o != a["category_id"]]
            other = [o for o in categories if categories[o] != cat]
            labels = [("true", a["category_id"])]
            if same:
                labels.append(("lookalike", int(rng.choice(same))))
            labels.append(("other", int(rng.choice(other))))
            for kind, oid in labels:
                out.append(
                    {
                        "id": len(out),
                        "image_id": img["id"],
                        "category_id": oid,
                        "bbox": a["bbox"],
                        "score": 0.5,
                        "probe": kind,
                    }
                )
        for _ in range(20):  # a background box that overlaps no object much
            w = float(rng.uniform(40, 200))
            h = float(w * rng.uniform(0.7, 1.4))
            box = [
                float(rng.uniform(0, img["width"] - w)),
                float(rng.uniform(0, img["height"] - h)),
                w,
                h,
            ]
            if all(iou_xywh(box, a["bbox"]) < 0.1 for a in anns):
                oid = int(rng.choice(list(categories)))
                out.append(
                    {
                        "id": len(out),
                        "image_id": img["id"],
                        "category_id": oid,
                        "bbox": box,
                        "score": 0.5,
                        "probe": "background",
                    }
                )
                break
    return out
