"""Appearance compared where the flow says it must agree (beyond the paper's five tests).

The paper's FColor compares the colours of the whole masked template with the crop at the
mapped positions: one global NCC, dominated by the colour layout that look-alikes share (two
flavours of one product line, two apples). These tests compare *local* appearance along the same
correspondences, which is where a look-alike differs (text, logos, texture, shape details):

* ``FFeat`` = (mean cosine similarity + 1) / 2 of FlowMatchNet's encoder features of the template
  at p and of the crop at flow(p) (``Matches.head.features``, one stride, on an even
  subsample of the template points); a point mapped outside the crop counts as 0 similarity.
* ``FTex`` = (weighted mean local NCC + 1) / 2 of the gray template against the crop warped into
  the template's frame by the flow: NCC in a Gaussian window, masked (normalised convolution),
  both images at the coarser of the two resolutions, each pixel weighted by the template's local
  contrast so that textured parts decide. A flat template gives 0.5 (no evidence).

* ``FSame`` = the mean over the sampled points of the verification head's probability that the
  point landed on the template's object (:mod:`flowverify.match.head`, ``head.same``).

All scores lie in [0, 1]; higher passes. The checks ``FFeat``, ``FTex`` and ``FSame``
(:mod:`flowverify.verify.checks`) call these functions.
"""

from __future__ import annotations

import cv2
import numpy as np

from flowverify.geometry import inside
from flowverify.match.layout import FEATURE_CHANNELS
from flowverify.verify.flow_scores import _sample

FEATURE_STRIDE = (
    8  # the encoder level FFeat reads (chosen on val: benchmarks/studies/verify_diagnose.py)
)
NCC_WINDOW = 2.5  # Gaussian window sigma in pixels of the coarser image
MIN_CONTRAST = 2.0  # grey levels: template texture below this carries no evidence


def feature_score(point_features: np.ndarray, stride: int = FEATURE_STRIDE) -> float:
    """FFeat from ``Matches.head.features`` (``[n x FEATURE_DIM]``)."""
    if len(point_features) == 0:
        return 0.0
    lo, hi = FEATURE_CHANNELS[stride]
    sim = point_features[:, lo:hi].sum(1)
    return float(np.clip((sim.mean() + 1) / 2, 0.0, 1.0))


def gray(image: np.ndarray) -> np.ndarray:
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return img.astype(np.float32)


def _spread(xy: np.ndarray) -> float:
    """Determinant of the 2 x 2 covariance of the points ``xy [N x 2]`` (N >= 2), from the
    coordinate columns (``np.cov`` on the transposed array costs 10x more at 40,000 points)."""
    x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
    x -= x.mean()
    y -= y.mean()
    n = len(x) - 1
    sxx, syy, sxy = x @ x / n, y @ y / n, x @ y / n
    return float(sxx * syy - sxy * sxy)


def _scale(template_xy: np.ndarray, crop_xy: np.ndarray) -> float:
    """Crop pixels per template pixel along the flow (square root of the ratio of spreads)."""
    st = np.sqrt(max(_spread(template_xy), 1e-9))
    sc = np.sqrt(max(_spread(crop_xy), 1e-9))
    return float(np.sqrt(sc / st))


def texture_score(
    template: np.ndarray,
    crop: np.ndarray,
    template_xy: np.ndarray,
    crop_xy: np.ndarray,
    crop_gray: np.ndarray | None = None,
) -> float:
    """FTex of one viewpoint; ``crop_gray``: the crop's gray levels (``gray(crop)``), when the
    caller shares them between viewpoints."""
    h, w = template.shape[:2]
    ok = inside(crop_xy, (0, 0, crop.shape[1], crop.shape[0]))
    if ok.sum() < 16:
        return 0.0
    if not ok.all():
        template_xy, crop_xy = template_xy[ok], crop_xy[ok]
    k = _scale(template_xy, crop_xy)
    c = np.clip(template_xy[:, 0].astype(int), 0, w - 1)
    r = np.clip(template_xy[:, 1].astype(int), 0, h - 1)
    sigma_pre = 0.5 * np.sqrt(1 / k**2 - 1) if k < 1 else 0.0  # the crop is coarser
    sigma = NCC_WINDOW * max(1.0, 1.0 / k)
    t, y0, x0 = _template_window(template, r, c, sigma, sigma_pre)
    mask = np.zeros(t.shape, np.float32)
    warped = np.zeros(t.shape, np.float32)
    mask[r - y0, c - x0] = 1.0
    levels = gray(crop) if crop_gray is None else crop_gray
    warped[r - y0, c - x0] = _sample(levels[..., None], crop_xy)[:, 0]
    return _windowed_ncc(t, warped, mask, sigma)


def _template_window(
    template: np.ndarray, r: np.ndarray, c: np.ndarray, sigma: float, sigma_pre: float
) -> tuple[np.ndarray, int, int]:
    """The template's gray levels around the points (rows ``r``, columns ``c``), blurred by
    ``sigma_pre`` to the crop's resolution, and the window's top-left ``(y0, x0)``.

    Only the points' bounding box and the blurs' reach around it matter (OpenCV's kernel
    radius is 4 sigma): the same values as on the whole template, on fewer pixels."""
    h, w = template.shape[:2]
    reach = int(np.ceil(4 * sigma)) + 2
    pre = int(np.ceil(4 * sigma_pre)) + 2 if sigma_pre else 0

    def span(lo: int, hi: int, size: int, margin: int) -> tuple[int, int]:
        return max(int(lo) - margin, 0), min(int(hi) + margin + 1, size)

    (oy0, oy1), (ox0, ox1) = (
        span(r.min(), r.max(), h, reach + pre),
        span(c.min(), c.max(), w, reach + pre),
    )
    (y0, y1), (x0, x1) = span(r.min(), r.max(), h, reach), span(c.min(), c.max(), w, reach)
    t = gray(template[oy0:oy1, ox0:ox1])
    if sigma_pre:  # bring the template to the crop's resolution
        t = cv2.GaussianBlur(t, (0, 0), sigma_pre)
    return np.ascontiguousarray(t[y0 - oy0 : y1 - oy0, x0 - ox0 : x1 - ox0]), y0, x0


def _windowed_ncc(t: np.ndarray, warped: np.ndarray, mask: np.ndarray, sigma: float) -> float:
    """FTex from the template ``t`` and the crop warped onto it at the points ``mask``: the
    Gaussian-windowed (``sigma``) normalised cross-correlation, weighted by the template's
    local contrast, mapped to [0, 1]."""

    def blur(x):
        return cv2.GaussianBlur(x, (0, 0), sigma)

    m = blur(mask)
    valid = (mask > 0) & (m > 0.5)
    if valid.sum() < 16:
        return 0.0
    den = np.maximum(m, 1e-6)
    mt, mw = blur(mask * t) / den, blur(mask * warped) / den
    vt = np.maximum(blur(mask * t * t) / den - mt**2, 0)
    vw = np.maximum(blur(mask * warped * warped) / den - mw**2, 0)
    cov = blur(mask * t * warped) / den - mt * mw
    ncc = cov / np.sqrt(vt * vw + MIN_CONTRAST**4)
    weight = np.sqrt(vt)[valid]
    weight = np.where(weight > MIN_CONTRAST, weight, 0.0)
    if weight.sum() < 1e-6:
        return 0.5
    return float(np.clip((np.dot(ncc[valid], weight) / weight.sum() + 1) / 2, 0.0, 1.0))


def same_score(matches) -> float:
    """FSame of one viewpoint's :class:`flowverify.match.matches.Matches`: the mean of the head's
    per-point probabilities (``Matches.head.same``); 0 without points."""
    same = matches.head.same if matches.head is not None else None
    if same is None:
        raise ValueError("FSame needs a matcher with a verification head")
    return float(same.mean()) if len(same) else 0.0
