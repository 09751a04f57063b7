"""The FlowVerify tests on one template viewpoint's correspondences (paper §4.1, tests 2-5).

Inputs: the template image, the crop, and :class:`flowverify.match.api.Matches` (template pixel
centres and their crop positions, crop pixels). All scores lie in [0, 1]; higher passes.

* FColor = (NCC(T(I), D) + 1) / 2 over the masked template pixels mapped inside the crop: the
  template's colours against the crop's colours (bilinear) at the mapped positions, all three
  channels. A constant patch on either side makes NCC undefined: FColor = 0.5 (no evidence).
* FRigidity: see :mod:`flowverify.verify.rigidity`.
* FPrecision = share of template pixels mapped inside the detector's box.
* FRecall = IoU of the box spanned by the pixels mapped inside the crop with the detector's box.
"""

from __future__ import annotations

import cv2
import numpy as np

from flowverify.geometry import inside, iou_xywh
from flowverify.verify.rigidity import (
    GUIDED_ITERATIONS,
    GUIDED_POINTS,
    GUIDED_POOL,
    MAX_POINTS,
    PAPER_ITERATIONS,
    guided_ransac_batch,
    paper_failure_reason,
    paper_ransac_batch,
    rigidity,
    stratified_subset,
)


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear colours ``[N x 3]`` at pixel-centre coordinates ``xy``. The points are laid out
    as rows of 1024 (OpenCV's remap takes maps of at most 32767 pixels a side)."""
    n = len(xy)
    width = 1024
    rows = max(1, -(-n // width))
    maps = np.zeros((rows * width, 2), np.float32)
    maps[:n] = xy - 0.5
    maps = maps.reshape(rows, width, 2)
    out = cv2.remap(
        image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    channels = image.shape[2] if image.ndim == 3 else 1
    return out.reshape(-1, channels)[:n].astype(np.float64)


def flow_color(
    template: np.ndarray,
    crop: np.ndarray,
    template_xy: np.ndarray,
    crop_xy: np.ndarray,
    template_rgb: np.ndarray | None = None,
) -> float:
    """FColor; ``template_rgb [N x C]`` (optional): the template's colours at ``template_xy``
    when the matcher read them at enrolment (pixel centres: the same values sampling gives)."""
    side_h, side_w = crop.shape[:2]
    ok = inside(crop_xy, (0, 0, side_w, side_h))
    if ok.sum() < 8:
        return 0.0
    if not ok.all():  # (no copies when every point landed in the crop)
        template_xy, crop_xy = template_xy[ok], crop_xy[ok]
        template_rgb = None if template_rgb is None else template_rgb[ok]
    if template_rgb is None:
        a = _sample(template, template_xy).ravel()
    else:
        a = template_rgb.astype(np.float64).ravel()
    b = _sample(crop, crop_xy).ravel()
    a, b = a - a.mean(), b - b.mean()
    den = np.linalg.norm(a) * np.linalg.norm(b)
    if den < 1e-6 * max(len(a), 1):
        return 0.5
    return float((np.dot(a, b) / den + 1) / 2)


def flow_precision(crop_xy: np.ndarray, box_in_crop) -> float:
    return float(inside(crop_xy, box_in_crop).mean()) if len(crop_xy) else 0.0


def flow_recall(crop_xy: np.ndarray, crop_side: float, box_in_crop) -> float:
    ok = inside(crop_xy, (0, 0, crop_side, crop_side))
    if ok.sum() < 2:
        return 0.0
    xs, ys = crop_xy[ok, 0], crop_xy[ok, 1]  # 1-D copies: a reduction over rows of 2 is slow
    x0, y0 = xs.min(), ys.min()
    return iou_xywh((x0, y0, xs.max() - x0, ys.max() - y0), box_in_crop)


# The tests as the verifier calls them (see flowverify.verify.registry): (template, crop, matches,
# box_in_crop, config) -> score, or (score, reason).


def fcolor(template, crop, matches, box_in_crop, config) -> float:
    rgb = matches.extras.get("template_rgb")
    return flow_color(template, crop, matches.template_xy, matches.crop_xy, rgb)


def frigid(template, crop, matches, box_in_crop, config) -> tuple[float, str]:
    return frigid_batch([template], crop, [matches], box_in_crop, config)[0]


def frigid_batch(templates, crop, matches, box_in_crop, config) -> list[tuple[float, str]]:
    """FRigid of several viewpoints of one crop: ``config.rigidity_sample`` "paper" (the paper's
    RANSAC, one viewpoint at a time) or "guided" (:func:`guided_ransac_batch` over all of them
    with ``plain``). A viewpoint's score does not depend on the others in the call."""
    threshold = config.rigidity_threshold_px * crop.shape[0] / 256  # set at 256-px crops
    if config.rigidity_sample == "guided" and config.rigidity_method == "plain":
        # every viewpoint padded to GUIDED_POINTS, so its arithmetic is the same whichever
        # viewpoints share the pass (verdict and score mode agree exactly)
        k, size = len(matches), GUIDED_POINTS
        a, b = np.zeros((k, size, 2)), np.zeros((k, size, 2))
        conf, valid = np.zeros((k, size)), np.zeros((k, size), bool)
        for j, m in enumerate(matches):
            chosen = m.extras.get("rigid_subset")  # chosen at enrolment, where the matcher can
            sub = (
                np.flatnonzero(chosen)
                if chosen is not None
                else stratified_subset(m.template_xy, size)
            )
            a[j, : len(sub)], b[j, : len(sub)] = m.template_xy[sub], m.crop_xy[sub]
            if m.confidence is not None:
                conf[j, : len(sub)] = m.confidence[sub]
            valid[j, : len(sub)] = True
        pool = GUIDED_POOL if all(m.confidence is not None for m in matches) else 1.0
        score, _, ok = guided_ransac_batch(
            a, b, valid, conf, threshold, GUIDED_ITERATIONS, config.seed, pool
        )
        return [
            (float(s), "" if o else "degenerate correspondences")
            for s, o in zip(score, ok, strict=True)
        ]
    if config.rigidity_method == "plain":  # the paper's sample: all viewpoints in one call
        pairs = [(m.template_xy, m.crop_xy) for m in matches]
        score, ok, _ = paper_ransac_batch(pairs, threshold, PAPER_ITERATIONS, config.seed)
        return [
            (float(s), "" if o else paper_failure_reason(a, b, config.seed, MAX_POINTS))
            for s, o, (a, b) in zip(score, ok, pairs, strict=True)
        ]
    out = []
    for m in matches:
        guided = config.rigidity_sample == "guided"
        rig = rigidity(
            m.template_xy,
            m.crop_xy,
            config.rigidity_method,
            threshold,
            GUIDED_ITERATIONS if guided else PAPER_ITERATIONS,
            config.seed,
            GUIDED_POINTS if guided else MAX_POINTS,
            config.rigidity_sample,
            m.confidence,
        )
        out.append((rig.score, rig.reason))
    return out


def fprec(template, crop, matches, box_in_crop, config) -> float:
    return flow_precision(matches.crop_xy, box_in_crop)


def frec(template, crop, matches, box_in_crop, config) -> float:
    return flow_recall(matches.crop_xy, crop.shape[0], box_in_crop)
