"""Why a false positive is false: the kinds a verifier should catch.

For every false positive (under COCO matching at IoU 0.5), by its best overlap with the image's
ground truth (crowd boxes included):

* ``look-alike``: IoU >= 0.5 with an object of another id in the same look-alike group
  (family or category): the instance-level mistake the paper is about;
* ``other object``: IoU >= 0.5 with an object of an unrelated id;
* ``poor box``: the right object overlapped, but 0.1 <= IoU < 0.5 (or a duplicate);
* ``background``: none of these.
"""

from __future__ import annotations

import numpy as np

from flowverify.evaluate.coco_eval import MatchFlags
from flowverify.formats.coco import Detections, GroundTruth
from flowverify.geometry import iou_matrix_coco

KINDS = ("look-alike", "other object", "poor box", "background")


def fp_kinds(
    gt: GroundTruth, dets: Detections, flags: MatchFlags, groups: dict[int, str]
) -> list[str | None]:
    """The kind of each detection that is a false positive (None for the others)."""
    by_image: dict = {}
    for j, img in enumerate(gt.ann_image_ids):
        by_image.setdefault(img, []).append(j)
    out: list[str | None] = [None] * len(dets)
    fp = flags.evaluated & ~flags.tp & ~flags.ignored
    for i in np.nonzero(fp)[0]:
        anns = by_image.get(dets.image_ids[i], [])
        if not anns:
            out[i] = "background"
            continue
        boxes = gt.ann_boxes_xywh[anns]
        iou = iou_matrix_coco(dets.boxes_xywh[i : i + 1], boxes, np.zeros(len(anns), bool))[0]
        cats = gt.ann_category_ids[anns]
        cat = int(dets.category_ids[i])
        mine = cats == cat
        others = ~mine & (iou >= 0.5)
        if others.any():
            best = int(cats[others][np.argmax(iou[others])])
            same = groups.get(best) is not None and groups.get(best) == groups.get(cat)
            out[i] = "look-alike" if same else "other object"
        elif (iou[mine] >= 0.1).any():
            out[i] = "poor box"
        else:
            out[i] = "background"
    return out


def count_kinds(kinds: list[str | None], mask: np.ndarray) -> dict[str, int]:
    """How many false positives of each kind among the detections where ``mask``."""
    counts = dict.fromkeys(KINDS, 0)
    for k, m in zip(kinds, mask, strict=True):
        if m and k is not None:
            counts[k] += 1
    return counts
