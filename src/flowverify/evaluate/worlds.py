"""Random COCO ground truth and detections, seeded: the evaluator's tests and the certification's
validation run on them.

The worlds include what trips evaluators: images without ground truth, classes without
detections, classes without ground truth, crowd boxes, tied scores, more detections per image
than the per-image cap, and string image ids.
"""

from __future__ import annotations

import numpy as np


def random_world(
    seed: int, n_images: int = 25, n_cats: int = 5, string_ids: bool = False, max_dets: int = 100
):
    rng = np.random.default_rng(seed)
    image_ids = [f"img_{i:03d}" if string_ids else int(i + 1) for i in rng.permutation(n_images)]
    images = [
        {"id": img, "width": 640, "height": 480, "file_name": f"{img}.jpg"} for img in image_ids
    ]
    cats = list(range(1, n_cats + 1))
    no_dets_cat = cats[-1]  # a class with ground truth but no detections
    no_gt_cat = cats[-2]  # a class with detections but no ground truth
    anns = []
    for img in image_ids:
        if rng.random() < 0.2:
            continue  # an image without ground truth
        for _ in range(rng.integers(1, 6)):
            cat = int(rng.choice([c for c in cats if c != no_gt_cat]))
            x, y = rng.uniform(0, 500), rng.uniform(0, 380)
            w, h = rng.uniform(8, 140), rng.uniform(8, 100)
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": img,
                    "category_id": cat,
                    "bbox": [x, y, w, h],
                    "area": w * h,
                    "iscrowd": int(rng.random() < 0.05),
                }
            )
    dets = []
    # a few images get more detections than the per-image cap
    crowded = set(rng.choice(len(image_ids), size=2, replace=False).tolist())
    score_pool = np.round(rng.uniform(0, 1, 12), 2)  # few distinct values: many ties
    for k, img in enumerate(image_ids):
        gts = [a for a in anns if a["image_id"] == img]
        n = max_dets + 20 if k in crowded else int(rng.integers(0, 12))
        for _ in range(n):
            if gts and rng.random() < 0.6:
                g = gts[int(rng.integers(len(gts)))]
                x, y, w, h = (np.asarray(g["bbox"]) + rng.normal(0, 6, 4)).tolist()
                w, h = max(w, 2.0), max(h, 2.0)
                cat = g["category_id"] if rng.random() < 0.8 else int(rng.choice(cats[:-1]))
            else:
                x, y = rng.uniform(0, 500), rng.uniform(0, 380)
                w, h = rng.uniform(8, 140), rng.uniform(8, 100)
                cat = int(rng.choice(cats[:-1]))
            if cat == no_dets_cat:
                continue
            score = float(rng.choice(score_pool)) if rng.random() < 0.5 else float(rng.uniform())
            dets.append(
                {
                    "id": len(dets),
                    "image_id": img,
                    "category_id": cat,
                    "bbox": [x, y, w, h],
                    "score": score,
                }
            )
    gt = {
        "images": images,
        "annotations": anns,
        "categories": [{"id": c, "name": f"c{c}"} for c in cats],
    }
    return gt, dets
