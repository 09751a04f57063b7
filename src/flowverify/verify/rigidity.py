"""Flow rigidity (paper §4.1, test 3): how much of the flow a rigid motion explains.

Each estimator takes matched points ``template_xy [N x 2]`` and ``crop_xy [N x 2]`` and returns a
:class:`RigidityResult` ``(score, model, inliers, ok)``; it never raises on degenerate input
(too few points, collinear points, a failed fit): it returns ``ok=False`` and score 0.

* ``plain``: the paper's test. RANSAC over 8-point fundamental matrices (Hartley-normalised,
  rank 2 enforced), Sampson distance below ``threshold`` px; score = inlier ratio.
* ``magsac``: OpenCV's USAC MAGSAC++ fundamental matrix; score = its inlier ratio.
* ``gric``: model selection. A nearly planar object (a box face, a label) makes F ill-posed,
  F = [e']x H fits any homography plus an epipole, so a wrong flow can look rigid. Fit both a
  homography and F, and score each with Torr's GRIC; when the homography wins, the score is the
  homography's inlier ratio (the stricter model), otherwise F's.

All RANSAC loops are seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MAX_POINTS = 600  # correspondences used (a seeded random subset of the dense flow)


@dataclass(frozen=True)
class RigidityResult:
    """``score`` in [0, 1]; ``model`` "F", "H" or ""; ``inliers [N] bool`` over the points used."""

    score: float
    model: str
    inliers: np.ndarray
    ok: bool
    reason: str = ""


def _fail(n: int, reason: str) -> RigidityResult:
    return RigidityResult(0.0, "", np.zeros(n, dtype=bool), False, reason)


def _check(a: np.ndarray, b: np.ndarray) -> str:
    if len(a) < 8:
        return f"fewer than 8 correspondences ({len(a)})"
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return "non-finite correspondences"
    for pts, name in ((a, "template"), (b, "crop")):
        centred = pts - pts.mean(0)
        s = np.linalg.svd(centred, compute_uv=False)
        if s[0] < 1e-6 or s[1] / s[0] < 1e-3:
            return f"{name} points are collinear or coincide"
    return ""


def _normalise(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = p.mean(0)
    s = np.sqrt(2) / max(np.sqrt(((p - c) ** 2).sum(1)).mean(), 1e-12)
    t = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])
    return np.c_[p, np.ones(len(p))] @ t.T, t


def eight_point_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fundamental matrices ``[K x 3 x 3]`` from K samples of 8 normalised point pairs ``[K x 8 x 3]``."""
    x1, y1 = a[..., 0], a[..., 1]
    x2, y2 = b[..., 0], b[..., 1]
    ones = np.ones_like(x1)
    m = np.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, ones], -1)  # [K x 8 x 9]
    _, _, vt = np.linalg.svd(m)
    f = vt[:, -1].reshape(-1, 3, 3)
    u, s, vt = np.linalg.svd(f)
    s[:, 2] = 0
    return u @ (s[..., None] * vt)


def sampson(f: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sampson distances ``[K x N]`` (pixels) of homogeneous points ``a, b [N x 3]`` under ``f [K x 3 x 3]``."""
    fa = a @ f.transpose(0, 2, 1)  # [K x N x 3]: F a (matrix products, far faster than einsum)
    ftb = b @ f  # F^T b
    num = (fa * b).sum(-1) ** 2
    den = fa[..., 0] ** 2 + fa[..., 1] ** 2 + ftb[..., 0] ** 2 + ftb[..., 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def plain_ransac_f(
    a: np.ndarray, b: np.ndarray, threshold: float, iterations: int, seed: int
) -> tuple[np.ndarray | None, np.ndarray]:
    """The paper's RANSAC: 8-point F hypotheses, best by inlier count; ``(F, inliers)``."""
    rng = np.random.default_rng(seed)
    na, ta = _normalise(a)
    nb, tb = _normalise(b)
    idx = np.stack([rng.choice(len(a), 8, replace=False) for _ in range(iterations)])
    fn = eight_point_batch(na[idx], nb[idx])
    f = np.einsum("ji,kjl,lm->kim", tb, fn, ta)  # denormalise: Tb^T F Ta
    ha, hb = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    d = sampson(f, ha, hb)
    counts = (d < threshold).sum(1)
    best = int(np.argmax(counts))
    return f[best], d[best] < threshold


def _gric(residual_sq: np.ndarray, sigma: float, d: int, k: int) -> float:
    """Torr's GRIC: sum of robust residuals + lambda1 * d * n + lambda2 * k (r = 4 for two views)."""
    n, r = len(residual_sq), 4
    rho = np.minimum(residual_sq / sigma**2, 2.0 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


def rigidity(
    template_xy: np.ndarray,
    crop_xy: np.ndarray,
    method: str = "plain",
    threshold: float = 2.0,
    iterations: int = 200,
    seed: int = 0,
    max_points: int = MAX_POINTS,
) -> RigidityResult:
    """Rigidity score of the correspondences with the chosen estimator (see module docs)."""
    a = np.asarray(template_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(crop_xy, dtype=np.float64).reshape(-1, 2)
    if len(a) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(a), max_points, replace=False))
        a, b = a[keep], b[keep]
    reason = _check(a, b)
    if reason:
        return _fail(len(a), reason)
    try:
        if method == "plain":
            f, inl = plain_ransac_f(a, b, threshold, iterations, seed)
            return RigidityResult(float(inl.mean()), "F", inl, True)
        cv2.setRNGSeed(seed)
        if method == "magsac":
            f, mask = cv2.findFundamentalMat(
                a, b, cv2.USAC_MAGSAC, threshold, 0.999, iterations * 10
            )
            if f is None or mask is None:
                return _fail(len(a), "MAGSAC found no fundamental matrix")
            inl = mask.ravel().astype(bool)
            return RigidityResult(float(inl.mean()), "F", inl, True)
        if method == "gric":
            f, inl_f = plain_ransac_f(a, b, threshold, iterations, seed)
            h, mask_h = cv2.findHomography(
                a, b, cv2.RANSAC, threshold, maxIters=iterations * 10, confidence=0.999
            )
            if h is None:
                return RigidityResult(float(inl_f.mean()), "F", inl_f, True)
            inl_h = mask_h.ravel().astype(bool)
            proj = cv2.perspectiveTransform(a.reshape(-1, 1, 2), h).reshape(-1, 2)
            res_h = ((proj - b) ** 2).sum(1)
            res_f = sampson(f[None], np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))])[0] ** 2
            sigma = threshold / 2.0
            if _gric(res_h, sigma, d=2, k=8) <= _gric(res_f, sigma, d=3, k=7):
                return RigidityResult(float(inl_h.mean()), "H", inl_h, True)
            return RigidityResult(float(inl_f.mean()), "F", inl_f, True)
    except cv2.error as exc:
        return _fail(len(a), f"OpenCV failed: {str(exc).splitlines()[-1][:80]}")
    raise ValueError(f"unknown rigidity method {method!r}: use plain, magsac or gric")


METHODS = ("plain", "magsac", "gric")
