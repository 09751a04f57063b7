"""SimObj, the similar-object test (paper §4.1, test 1).

For a detection D with detector confidence c(D), look for detections D' of *another* object in
the same image that overlap D. SimObj(D) = min over those D' of max(0, c(D) - c(D')); the test is
``SimObj > eta_diff`` (paper default 0.0).

The authors' published scores (``SimObj_0.5.json``) differ from the paper's text in two ways,
and the defaults follow the published scores, which they reproduce exactly:

* overlap is IoU **strictly above** ``eta_iou`` with the legacy pixel convention (a box spans
  ``w + 1`` by ``h + 1`` pixels, as in the Faster R-CNN code TDID builds on); the text says
  "at least" and does not name a convention.
* a detection with no such D' gets c(D), not 1 (``isolated="score"``); with ``eta_diff = 0`` both
  pass whenever c(D) > 0. ``isolated="one"`` gives the text's value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.geometry import iou_matrix_pixel


@dataclass(frozen=True)
class SimObjConfig:
    """``iou``: eta_iou, the overlap above which D' competes with D; ``isolated``: "score" | "one"."""

    iou: float = 0.5
    isolated: str = "score"

    def __post_init__(self) -> None:
        if not 0.0 <= self.iou <= 1.0:
            raise InputError(f"SimObj iou must be in [0, 1], got {self.iou}")
        if self.isolated not in ("score", "one"):
            raise InputError(f"SimObj isolated must be 'score' or 'one', got {self.isolated!r}")


def simobj_scores(dets: Detections, config: SimObjConfig = SimObjConfig()) -> np.ndarray:
    """Return SimObj per detection, ``[N] float64``, aligned with ``dets``."""
    out = np.empty(len(dets), dtype=np.float64)
    by_image = dets.by_image()
    isolated = dets.scores if config.isolated == "score" else np.ones(len(dets))
    for members in by_image.values():
        idx = np.asarray(members)
        s = dets.scores[idx]
        cats = dets.category_ids[idx]
        rival = (iou_matrix_pixel(dets.boxes_xywh[idx]) > config.iou) & (
            cats[:, None] != cats[None]
        )
        diff = np.where(rival, np.maximum(0.0, s[:, None] - s[None]), np.inf)
        best = diff.min(axis=1)
        out[idx] = np.where(rival.any(axis=1), best, isolated[idx])
    return out
