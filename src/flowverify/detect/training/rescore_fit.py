"""Fit the detector's box re-scoring on training scenes (cached features): run the trained
heads with every training object of the scene's family as a query, label each kept box (IoU >=
0.5 with a box of that object), fit the logistic combiner."""

from __future__ import annotations

import numpy as np

from flowverify.detect.api import Detector
from flowverify.detect.rescore import Rescorer, fit, logit
from flowverify.detect.training.cache import Cache
from flowverify.evaluate.auroc import auroc
from flowverify.geometry import iou_matrix_coco


def collect(
    detector: Detector, cache: Cache, scenes: list[int], rng: np.random.Generator, absent: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[N x 4]`` and labels ``[N]`` of the kept boxes of ``scenes``, queried with the
    objects present and ``absent`` others (half of them look-alikes of a present object)."""
    import torch

    finish = detector.encoder.rest  # the tuned blocks, where the cache holds their input
    for oid in cache.object_ids:
        t = cache.templates[oid]
        detector.enroll_features(oid, [finish(f.float()) for f in t["feats"]], t["cells"])
    xs, ys = [], []
    for k in scenes:
        feat = finish(torch.from_numpy(cache.feats[k].astype(np.float32))[None])
        gt = cache.boxes[k]
        present = sorted(set(gt[:, 0].astype(int).tolist()))
        look = {o for p in present for o in cache.groups[cache.templates[p]["group"]]}
        look = sorted(look - set(present))
        others = sorted(set(cache.object_ids) - set(present) - set(look))
        pick = rng.permutation(look)[: absent // 2].tolist()
        pick += rng.permutation(others)[: absent - len(pick)].tolist()
        queries = present + [int(q) for q in pick]
        for cat, boxes, head_score, feats, _ in detector.candidates(feat, queries):
            mine = gt[(gt[:, 0] == cat) & (gt[:, 5] == 0), 1:5]
            label = np.zeros(len(boxes), bool)
            if len(mine):
                xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], 1)
                g = np.concatenate([mine[:, :2], mine[:, 2:] - mine[:, :2]], 1)
                label = iou_matrix_coco(xywh, g, np.zeros(len(g), bool)).max(1) >= 0.5
            xs.append(np.concatenate([logit(head_score)[:, None], feats], 1))
            ys.append(label)
    return np.concatenate(xs), np.concatenate(ys)


def fit_rescorer(
    detector: Detector, caches: list[Cache], scenes_per_cache: int = 80, seed: int = 0
) -> tuple[Rescorer, dict]:
    """The fitted combiner and its training figures (boxes, positives, AUROC before/after)."""
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for cache in caches:
        n = len(cache.boxes)
        scenes = sorted(rng.choice(n, min(scenes_per_cache, n), replace=False).tolist())
        x, y = collect(detector, cache, scenes, rng)
        xs.append(x)
        ys.append(y)
    x, y = np.concatenate(xs), np.concatenate(ys)
    rescorer = fit(x, y)
    after = x @ rescorer.weights + rescorer.bias
    stats = {
        "boxes": len(y),
        "positives": int(y.sum()),
        "auroc_head": float(auroc(x[y, 0], x[~y, 0])),
        "auroc_rescored": float(auroc(after[y], after[~y])),
    }
    return rescorer, stats
