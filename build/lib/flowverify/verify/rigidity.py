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

Two ways to pick the correspondences RANSAC sees (``sample``):

* ``paper`` (the paper's configuration, the default): a seeded random subset of ``max_points``
  (600) of the dense flow, hypotheses drawn uniformly from it, 200 iterations; for ``plain``,
  vectorised over hypotheses and viewpoints (:func:`paper_ransac_batch`).
* ``guided`` (the fast one; batched for ``plain``, ``GUIDED_POINTS`` points and
  ``GUIDED_ITERATIONS`` iterations in the verifier): a spatially stratified subset of the template
  pixels (one per grid cell, :func:`flowverify.geometry.stratified_subset`, fixed per template so it is computed at
  enrolment), scored over all of it, with the 8-point hypotheses drawn from its most confident
  half (the network's ``confidence``), so far fewer iterations find the rigid motion. Every
  viewpoint of a crop is fitted in one vectorised pass (:func:`guided_ransac_batch`); a
  viewpoint's score does not depend on which other viewpoints share the pass.

All RANSAC loops are seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from flowverify.geometry import stratified_subset

MAX_POINTS = 600  # correspondences used (a seeded random subset of the dense flow)
PAPER_ITERATIONS = 200
SAMPLES = ("paper", "guided")
GUIDED_POINTS = 256  # the stratified subset the guided RANSAC scores
GUIDED_ITERATIONS = 32
GUIDED_POOL = 0.5  # share of the (most confident) points the guided hypotheses are drawn from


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


def eight_point_qr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """As :func:`eight_point_batch`, faster: the null vector of each 8 x 9 system is the last
    column of a complete QR of its transpose (exact for 8 points), and rank 2 is enforced by
    removing the smallest right singular direction, ``F (I - v3 v3^T)``, found by ``eigh``."""
    x1, y1 = a[..., 0], a[..., 1]
    x2, y2 = b[..., 0], b[..., 1]
    ones = np.ones_like(x1)
    m = np.stack([x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, ones], -2)  # [K x 9 x 8]
    q, _ = np.linalg.qr(m, mode="complete")
    f = q[..., -1].reshape(-1, 3, 3)
    _, vec = np.linalg.eigh(f.transpose(0, 2, 1) @ f)
    v3 = vec[..., 0]  # [K x 3], smallest eigenvalue first
    return f - (f @ v3[..., None]) * v3[:, None, :]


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
    iterations: int = PAPER_ITERATIONS,
    seed: int = 0,
    max_points: int = MAX_POINTS,
    sample: str = "paper",
    confidence: np.ndarray | None = None,
    subset: np.ndarray | None = None,
) -> RigidityResult:
    """Rigidity score of the correspondences with the chosen estimator (see module docs).

    ``sample="guided"``: ``subset`` (indices, default :func:`flowverify.geometry.stratified_subset` of
    ``max_points``) and ``confidence [N]`` (default: hypotheses from the whole subset)."""
    if sample not in SAMPLES:
        raise ValueError(f"unknown rigidity sample {sample!r}: use {' or '.join(SAMPLES)}")
    a = np.asarray(template_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(crop_xy, dtype=np.float64).reshape(-1, 2)
    if sample == "guided":
        keep = stratified_subset(a, max_points) if subset is None else np.asarray(subset)
        a, b = a[keep], b[keep]
        if method == "plain":
            return _guided_plain(a, b, confidence, keep, threshold, iterations, seed)
    elif method == "plain":
        score, ok, inl = paper_ransac_batch([(a, b)], threshold, iterations, seed, max_points)
        if not ok[0]:
            return _fail(min(len(a), max_points), paper_failure_reason(a, b, seed, max_points))
        return RigidityResult(float(score[0]), "F", inl[0], True)
    elif len(a) > max_points:
        a, b = _paper_subset(a, b, seed, max_points)
    reason = _check(a, b)
    if reason:
        return _fail(len(a), reason)
    try:
        cv2.setRNGSeed(seed)
        if method == "magsac":
            return _magsac(a, b, threshold, iterations)
        if method == "gric":
            return _gric_rigidity(a, b, threshold, iterations, seed)
    except cv2.error as exc:
        return _fail(len(a), f"OpenCV failed: {str(exc).splitlines()[-1][:80]}")
    raise ValueError(f"unknown rigidity method {method!r}: use plain, magsac or gric")


def _guided_plain(
    a: np.ndarray,
    b: np.ndarray,
    confidence: np.ndarray | None,
    keep: np.ndarray,
    threshold: float,
    iterations: int,
    seed: int,
) -> RigidityResult:
    """``plain`` with ``sample="guided"`` on the subset ``a, b`` (``keep``: its indices into
    ``confidence``)."""
    if len(a) < 8:
        return _fail(len(a), f"fewer than 8 correspondences ({len(a)})")
    conf = np.zeros(len(a)) if confidence is None else np.asarray(confidence)[keep]
    score, inl, ok = guided_ransac_batch(
        a[None],
        b[None],
        np.ones((1, len(a)), bool),
        conf[None].astype(np.float64),
        threshold,
        iterations,
        seed,
        pool=GUIDED_POOL if confidence is not None else 1.0,
    )
    if not ok[0]:
        return _fail(len(a), _check(a, b) or "degenerate correspondences")
    return RigidityResult(float(score[0]), "F", inl[0], True)


def _magsac(a: np.ndarray, b: np.ndarray, threshold: float, iterations: int) -> RigidityResult:
    """``magsac``: OpenCV's MAGSAC++ fundamental matrix (its RNG seeded by the caller)."""
    f, mask = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, threshold, 0.999, iterations * 10)
    if f is None or mask is None:
        return _fail(len(a), "MAGSAC found no fundamental matrix")
    inl = mask.ravel().astype(bool)
    return RigidityResult(float(inl.mean()), "F", inl, True)


def _gric_rigidity(
    a: np.ndarray, b: np.ndarray, threshold: float, iterations: int, seed: int
) -> RigidityResult:
    """``gric``: the inlier ratio of the homography or of F, whichever GRIC prefers."""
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


METHODS = ("plain", "magsac", "gric")
PAPER_CHUNK = 4  # viewpoints per vectorised pass: 4 x 200 hypotheses x 600 points per array


def _paper_subset(a: np.ndarray, b: np.ndarray, seed: int, max_points: int):
    """The paper's seeded random subset of ``max_points`` correspondences (all when fewer)."""
    if len(a) <= max_points:
        return a, b
    keep = np.sort(np.random.default_rng(seed).choice(len(a), max_points, replace=False))
    return a[keep], b[keep]


def paper_failure_reason(a: np.ndarray, b: np.ndarray, seed: int, max_points: int) -> str:
    return _check(*_paper_subset(a, b, seed, max_points)) or "degenerate correspondences"


def paper_ransac_batch(
    pairs: list[tuple[np.ndarray, np.ndarray]],
    threshold: float,
    iterations: int = PAPER_ITERATIONS,
    seed: int = 0,
    max_points: int = MAX_POINTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's RANSAC (``plain``, ``sample="paper"``) for several viewpoints at once;
    ``(score [V], ok [V], inliers [V x max_points])``.

    Each viewpoint ``(template_xy, crop_xy)`` keeps its seeded random subset of ``max_points``
    correspondences; ``iterations`` 8-point hypotheses are drawn uniformly from it and scored
    by Sampson distance below ``threshold`` px over all of it; score = the best inlier ratio.
    Vectorised (:func:`guided_ransac_batch` with uniform draws), ``PAPER_CHUNK`` viewpoints a
    pass; every viewpoint is padded to ``max_points``, so its result does not depend on the
    others in the call.
    """
    v = len(pairs)
    a = np.zeros((v, max_points, 2))
    b = np.zeros((v, max_points, 2))
    valid = np.zeros((v, max_points), bool)
    for j, (ta, cb) in enumerate(pairs):
        ta, cb = _paper_subset(
            np.asarray(ta, np.float64).reshape(-1, 2),
            np.asarray(cb, np.float64).reshape(-1, 2),
            seed,
            max_points,
        )
        a[j, : len(ta)], b[j, : len(cb)], valid[j, : len(ta)] = ta, cb, True
    score, ok = np.zeros(v), np.zeros(v, bool)
    inliers = np.zeros((v, max_points), bool)
    conf = np.zeros((min(v, PAPER_CHUNK), max_points))
    for lo in range(0, v, PAPER_CHUNK):
        part = slice(lo, lo + PAPER_CHUNK)
        n = len(valid[part])
        score[part], inliers[part], ok[part] = guided_ransac_batch(
            a[part], b[part], valid[part], conf[:n], threshold, iterations, seed, pool=1.0
        )
    return score, ok, inliers


def _degenerate(a: np.ndarray, valid: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``[V] bool``: fewer than 8 points, or points collinear / coincident (as :func:`_check`)."""
    w = valid[..., None]
    c = a - (a * w).sum(1, keepdims=True) / np.maximum(n, 1)[:, None, None]
    cov = np.einsum("vni,vnj->vij", c * w, c)
    ev = np.linalg.eigvalsh(cov)  # ascending; singular values squared
    s0, s1 = np.sqrt(np.maximum(ev[:, 1], 0)), np.sqrt(np.maximum(ev[:, 0], 0))
    return (n < 8) | (s0 < 1e-6) | (s1 < 1e-3 * s0)


def _normalise_batch(p: np.ndarray, valid: np.ndarray, n: np.ndarray):
    """Hartley normalisation per viewpoint: homogeneous points ``[V x M x 3]`` and ``T [V x 3 x 3]``."""
    w = valid[..., None]
    c = (p * w).sum(1) / n[:, None]
    dist = (np.sqrt(((p - c[:, None]) ** 2).sum(-1)) * valid).sum(1) / n
    s = np.sqrt(2) / np.maximum(dist, 1e-12)
    t = np.zeros((len(p), 3, 3))
    t[:, 0, 0] = t[:, 1, 1] = s
    t[:, 0, 2], t[:, 1, 2], t[:, 2, 2] = -s * c[:, 0], -s * c[:, 1], 1.0
    h = np.concatenate([p, np.ones((*p.shape[:2], 1))], -1)
    return h @ t.transpose(0, 2, 1), t


def guided_ransac_batch(
    a: np.ndarray,
    b: np.ndarray,
    valid: np.ndarray,
    confidence: np.ndarray,
    threshold: float,
    iterations: int,
    seed: int,
    pool: float = GUIDED_POOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Confidence-guided 8-point RANSAC for V viewpoints at once; ``(score [V], inliers [V x M],
    ok [V])``.

    ``a, b [V x M x 2]`` matched points (rows past a viewpoint's count padded, ``valid [V x M]``
    False there), ``confidence [V x M]``. Hypotheses: 8 of the ``GUIDED_POOL`` most confident
    valid points of each viewpoint (share ``pool``), the same seeded draw for every viewpoint; each scored by
    Sampson distance below ``threshold`` px over all valid points; score = best inlier ratio.
    Degenerate viewpoints get ``ok=False`` and score 0.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    v, m = valid.shape
    finite = np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
    n = valid.sum(1)
    ok = (finite | ~valid).all(1)
    a, b = np.where(valid[..., None], a, 0.0), np.where(valid[..., None], b, 0.0)
    ok &= ~_degenerate(a, valid, n) & ~_degenerate(b, valid, n)
    score = np.zeros(v)
    inliers = np.zeros((v, m), bool)
    if not ok.any() or iterations < 1:
        return score, inliers, ok
    sel = np.flatnonzero(ok)
    a, b, valid, n = a[sel], b[sel], valid[sel], n[sel]
    # viewpoint points ranked by confidence (stable: ties by index), invalid last
    rank = np.argsort(np.where(valid, -confidence[sel], np.inf), axis=1, kind="stable")
    idx = _hypothesis_points(rank, n, pool, iterations, seed)
    f = _hypotheses(a, b, valid, n, idx)
    inl = _sampson_inliers(f, a, b, valid, threshold)
    counts = inl.sum(-1)
    best = np.argmax(counts, axis=1)
    score[sel] = counts[np.arange(len(sel)), best] / n
    inliers[sel] = inl[np.arange(len(sel)), best]
    return score, inliers, ok


def _hypothesis_points(
    rank: np.ndarray, n: np.ndarray, pool: float, iterations: int, seed: int
) -> np.ndarray:
    """``[V x K x 8]`` point indices of the K hypotheses of each viewpoint: 8 of its ``pool``
    share of most confident points (``rank``: its points by confidence), one seeded draw for
    every viewpoint."""
    v, m = rank.shape
    pool = np.minimum(n, np.maximum(8, np.ceil(pool * n))).astype(int)
    draw = np.random.default_rng(seed).random((iterations, m))
    pick = np.empty((v, iterations, 8), np.int64)
    for size in np.unique(pool):  # viewpoints with one pool size share their draws
        keys = np.where(np.arange(m) < size, draw, np.inf)  # [K x M]
        pick[pool == size] = np.sort(np.argpartition(keys, 7, axis=-1)[..., :8], axis=-1)
    idx = np.take_along_axis(rank[:, None, :], pick.reshape(v, -1)[:, None, :], 2)
    return idx.reshape(v, iterations, 8)


def _hypotheses(
    a: np.ndarray, b: np.ndarray, valid: np.ndarray, n: np.ndarray, idx: np.ndarray
) -> np.ndarray:
    """The 8-point fundamental matrices ``[V x K x 3 x 3]`` of the points ``idx`` (Hartley
    normalised per viewpoint, then denormalised)."""
    v, iterations = idx.shape[:2]
    na, ta = _normalise_batch(a, valid, n)
    nb, tb = _normalise_batch(b, valid, n)
    gather = np.arange(v)[:, None, None]
    fn = eight_point_qr(
        na[gather, idx].reshape(-1, 8, 3), nb[gather, idx].reshape(-1, 8, 3)
    ).reshape(v, iterations, 3, 3)
    return tb.transpose(0, 2, 1)[:, None] @ fn @ ta[:, None]  # denormalise: Tb^T F Ta


def _sampson_inliers(
    f: np.ndarray, a: np.ndarray, b: np.ndarray, valid: np.ndarray, threshold: float
) -> np.ndarray:
    """``[V x K x M]``: whether each valid point's Sampson distance under each hypothesis ``f
    [V x K x 3 x 3]`` is below ``threshold`` px."""
    v, k, m = f.shape[0], f.shape[1], a.shape[1]
    ha = np.concatenate([a, np.ones((v, m, 1))], -1).transpose(0, 2, 1)  # [V' x 3 x M]
    hb = np.concatenate([b, np.ones((v, m, 1))], -1).transpose(0, 2, 1)
    # one matrix product per viewpoint for all K hypotheses: F a [V' x K x 3 x M] and the two
    # rows of F^T b the Sampson distance reads, [V' x K x 2 x M]
    fa = (f.reshape(v, 3 * k, 3) @ ha).reshape(v, k, 3, m)
    ftb = f.transpose(0, 1, 3, 2)[:, :, :2].reshape(v, 2 * k, 3) @ hb
    ftb = ftb.reshape(v, k, 2, m)
    # b^T F a, and its denominator, summed in place in the order of the whole-array expression
    # ((F a) . b with b's third coordinate 1): the same numbers, fewer temporary arrays
    num = fa[:, :, 0] * b[:, None, :, 0]
    num += fa[:, :, 1] * b[:, None, :, 1]
    num += fa[:, :, 2]
    num **= 2
    den = fa[:, :, 0] ** 2
    den += fa[:, :, 1] ** 2
    den += ftb[:, :, 0] ** 2
    den += ftb[:, :, 1] ** 2
    return (num < threshold**2 * np.maximum(den, 1e-12)) & valid[:, None]  # Sampson < threshold
