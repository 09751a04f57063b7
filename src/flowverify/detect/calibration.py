"""The detector's scores made comparable across objects, from a batch of images (no labels).

A one-shot detector scores some objects high in every image (a plain can fires on every round
shape) and others low even where they are, so that one image's top k can be one object's. Per
object, :func:`fit` takes the logit of its best box in each image of the batch and their median
over the images (an image without a box of the object counts at the object's lowest logit):
its *centre*, how high the object scores in a typical image. In most batches an object is absent
from most images, so the centre is the level of its best wrong box. The calibrated score is
``sigmoid(logit - centre)``: 0.5 for a box as good as the object's best box in its median image,
the same meaning for every object.

Per object this is one increasing function, so one object's boxes keep their order across the
images (its AP before a top-k cut is unchanged); what changes is which objects share an image's
top k (:func:`calibrated_top_k`). Adding a constant to one object's logits leaves the calibrated
scores as they were. The batch needs :data:`MIN_IMAGES` images at least, mostly of other things
than any one object; a single image cannot be calibrated (its best box of every object would
score 0.5). Why from the batch and not from background photos at enrolment: on the shifted eth80
val split, centres measured on 32 BSDS500 training photos lowered the detector's mAP (0.198 ->
0.189), centres from the scenes themselves did not (0.201); docs/benchmarks.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.detect import PER_OBJECT
from flowverify.errors import InputError

MIN_IMAGES = 8


def logit(p: np.ndarray) -> np.ndarray:
    """A score in 0..1 as a logit (clipped to +-13.8)."""
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def detector_cut(top_k: int, calibrate: bool) -> dict:
    """The :class:`~flowverify.detect.api.Detector`'s cut settings for ``top_k`` per image:
    that cut, or with ``calibrate`` each object's own top k and no cut of the image (the batch's
    :func:`calibrated_batch` cuts it)."""
    if calibrate:
        return {"top_k": None, "per_object": min(top_k, PER_OBJECT)}
    return {"top_k": top_k}


@dataclass(frozen=True)
class ScoreCalibration:
    """Per object (category id): its centre logit; ``images``: the images it was measured on."""

    centres: dict[int, float]
    images: int

    def __call__(self, category_id: int, scores: np.ndarray) -> np.ndarray:
        """Calibrated scores of one object's raw ``scores`` (probabilities in 0..1)."""
        if category_id not in self.centres:
            raise InputError(f"object {category_id} was not in the calibration batch")
        z = logit(np.asarray(scores, np.float64)) - self.centres[category_id]
        return 1 / (1 + np.exp(-z))

    def to_json(self) -> dict:
        return {"images": self.images, "centres": {str(c): v for c, v in self.centres.items()}}


def require_batch(images: int) -> None:
    """InputError unless a batch of ``images`` images can be calibrated (:data:`MIN_IMAGES`)."""
    if images < MIN_IMAGES:
        raise InputError(
            f"calibrating the detector's scores (--calibrate-scores) needs {MIN_IMAGES} images "
            f"at least, got {images}"
        )


def fit(records: list[dict], image_ids: list) -> ScoreCalibration:
    """The calibration of COCO result ``records`` over the images ``image_ids`` (every image
    detected in, with boxes or not; at least :data:`MIN_IMAGES`)."""
    images = list(dict.fromkeys(image_ids))
    require_batch(len(images))
    known = set(images)
    best: dict[int, dict] = {}
    for r in records:
        if r["image_id"] not in known:
            raise InputError(f"detection on image {r['image_id']!r}, not in the batch")
        per_image = best.setdefault(int(r["category_id"]), {})
        per_image[r["image_id"]] = max(per_image.get(r["image_id"], -np.inf), r["score"])
    centres = {}
    for cat, per_image in best.items():
        values = logit(np.array(list(per_image.values()), np.float64))
        values = np.concatenate([values, np.full(len(images) - len(values), values.min())])
        centres[cat] = float(np.median(values))
    return ScoreCalibration(centres, len(images))


def calibrated_top_k(
    records: list[dict], image_ids: list, top_k: int
) -> tuple[list[dict], ScoreCalibration]:
    """``records`` re-scored by their :func:`fit` and cut to the ``top_k`` best per image, best
    first within each image (images in ``image_ids`` order, fresh ids ``1..N``), and the
    calibration. The records should hold every object's own top k per image (a detector that
    keeps ``top_k`` per object and cuts no image), or the cut may miss a box it would keep."""
    calibration = fit(records, image_ids)
    raw = np.array([r["score"] for r in records], np.float64)
    centres = np.array([calibration.centres[int(r["category_id"])] for r in records])
    scores = 1 / (1 + np.exp(centres - logit(raw)))  # every record at once, as __call__ does
    by_image: dict = {i: [] for i in dict.fromkeys(image_ids)}
    for r, score in zip(records, scores.tolist(), strict=True):
        by_image[r["image_id"]].append({**r, "score": score})
    out = []
    for kept in by_image.values():
        kept.sort(key=lambda r: -r["score"])  # stable: ties keep the detector's order
        out += kept[:top_k]
    return [{**r, "id": i} for i, r in enumerate(out, 1)], calibration


def calibrated_batch(
    records: list[dict], images: list[dict], skipped: list, top_k: int
) -> list[dict]:
    """:func:`calibrated_top_k` over a batch's COCO ``images`` less the ``skipped``
    ``[(image_id, reason)]`` (what ``detect_images`` and the engines return)."""
    bad = {image_id for image_id, _ in skipped}
    return calibrated_top_k(records, [im["id"] for im in images if im["id"] not in bad], top_k)[0]
