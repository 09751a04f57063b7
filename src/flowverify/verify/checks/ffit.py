"""FFit (beyond the paper): does the box fit the object's visible part? The template points the
verification head says landed on the object (``Matches.head.same`` above one half) span a box in
the crop (their 2nd to 98th percentiles, so that a few stray points do not stretch it); FFit is
its IoU with the detector's box. Where FRec spans every mapped point, occluded ones included,
FFit spans what is seen of the object: a box on half an object, or on the object and its
occluder, scores low although the object is there."""

from __future__ import annotations

import numpy as np

from flowverify.geometry import iou_xywh
from flowverify.verify.checks.spec import HEAD, VerificationCheck, ViewInputs

MIN_POINTS = 8  # fewer points on the object span no box
SAME = 0.5  # the head's probability above which a point is on the object
SPAN = (2.0, 98.0)  # percentiles of the points' coordinates


def score(inputs: ViewInputs) -> float:
    m = inputs.matches
    head = m.head
    if head is None or head.same is None:
        raise ValueError("FFit needs a matcher with a verification head")
    on = m.crop_xy[head.sample][head.same > SAME]
    if len(on) < MIN_POINTS:
        return 0.0
    (x0, y0), (x1, y1) = np.percentile(on, SPAN, axis=0)
    return iou_xywh((x0, y0, x1 - x0, y1 - y0), inputs.box_in_crop)


CHECK = VerificationCheck(
    name="FFit",
    score=score,
    needs=frozenset({HEAD}),
    cost=5,
    grid=(0.2, 0.3, 0.4, 0.5, 0.6),
)
