"""The FlowVerify scores of one template viewpoint's correspondences (paper §4.1, tests 2-5): the
mathematics the checks of :mod:`flowverify.verify.checks` call.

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
