"""The same figures computed by pycocotools itself: the reference our evaluator is tested against.

pycocotools' ``loadRes`` writes ``id``, ``area``, ``iscrowd`` and ``segmentation`` into the result
dicts it is given, and ``COCOeval`` adds ``ignore`` to ground-truth annotations; both get deep
copies here, so callers' data are never changed.
"""

from __future__ import annotations

import contextlib
import copy
import io

import numpy as np

from flowverify.evaluate.coco_eval import EvalConfig


def pycocotools_figures(
    gt_dataset: dict, results: list[dict], config: EvalConfig = EvalConfig()
) -> dict:
    """Return ``{"map", "max_precision", "per_class": {cat: ap}}`` from ``COCOeval`` directly."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = copy.deepcopy(gt_dataset)
        gt.createIndex()
        if results:
            dt = gt.loadRes(copy.deepcopy(results))
        else:  # loadRes fails on an empty list
            dt = COCO()
            dt.dataset = {"images": copy.deepcopy(gt_dataset["images"]), "annotations": []}
            dt.createIndex()
        ev = COCOeval(gt, dt, "bbox")
        cats = (
            list(config.cat_ids)
            if config.cat_ids is not None
            else sorted(
                {c["id"] for c in gt_dataset.get("categories", [])}
                | {a["category_id"] for a in gt_dataset["annotations"]}
            )
        )
        cats = sorted(set(cats))  # COCOeval sorts and dedupes catIds
        ev.params.catIds = cats
        ev.params.iouThrs = np.array([config.iou])
        # COCOeval sorts maxDets; the cap we report is wherever max_dets lands.
        max_dets = sorted({1, 10, config.max_dets})
        ev.params.maxDets = max_dets
        ev.params.areaRng = [[0, 1e5**2]]
        ev.params.areaRngLbl = ["all"]
        ev.evaluate()
        ev.accumulate()
    precision = ev.eval["precision"][0, :, :, 0, max_dets.index(config.max_dets)]  # [R x K]
    keep = (precision > -1).all(axis=0)
    curve = precision[:, keep].mean(axis=1)
    return {
        "map": float(curve.mean()),
        "max_precision": float(curve[0]),
        "per_class": {c: float(precision[:, k].mean()) for k, c in enumerate(cats) if keep[k]},
    }
