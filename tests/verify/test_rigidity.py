"""Rigidity estimators: known geometry with injected outliers, degenerate input, planar scenes."""

import cv2
import numpy as np
import pytest

from flowverify.geometry import stratified_subset
from flowverify.verify.rigidity import (
    METHODS,
    guided_ransac_batch,
    paper_ransac_batch,
    rigidity,
)


def _two_views(n=600, depth=(4, 6), seed=0):
    rng = np.random.default_rng(seed)
    x = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(*depth, n)]
    th = 0.25
    rot = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])

    def proj(p):
        return 300 * p[:, :2] / p[:, 2:] + 128

    return proj(x), proj(x @ rot.T + np.array([0.6, 0.1, 0])), rng


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("outliers", [0.0, 0.3])
def test_inlier_ratio_of_a_true_two_view_flow(method, outliers):
    a, b, rng = _two_views()
    out = rng.random(len(a)) < outliers
    b = b.copy()
    b[out] = rng.uniform(0, 256, (out.sum(), 2))
    r = rigidity(a, b, method, threshold=1.0, seed=0)
    assert r.ok and abs(r.score - (1 - out.mean())) < 0.05


@pytest.mark.parametrize("method", METHODS)
def test_random_flow_is_not_rigid(method):
    a, _, rng = _two_views()
    r = rigidity(a, rng.uniform(0, 256, a.shape), method, threshold=1.0)
    assert r.score < 0.2


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    ("a", "b", "reason"),
    [
        (np.zeros((5, 2)), np.zeros((5, 2)), "fewer than 8"),  # too few
        (
            np.c_[np.arange(30.0), 2 * np.arange(30.0)],
            np.random.default_rng(0).uniform(0, 9, (30, 2)),
            "collinear",
        ),
        (np.ones((30, 2)), np.ones((30, 2)), "coincide"),
        (np.full((30, 2), np.nan), np.zeros((30, 2)), "non-finite"),
    ],
)
def test_degenerate_input_reports_instead_of_raising(method, a, b, reason):
    r = rigidity(a, b, method)
    assert not r.ok and r.score == 0.0 and reason in r.reason


def test_seeded():
    a, b, rng = _two_views(seed=3)
    b[:200] = rng.uniform(0, 256, (200, 2))
    assert rigidity(a, b, "plain", seed=7).score == rigidity(a, b, "plain", seed=7).score


def test_gric_prefers_the_homography_on_a_plane():
    # a planar object: F fits any homography, so model selection should pick H
    a, _, rng = _two_views(depth=(5, 5))
    h = np.array([[1.1, 0.1, 5], [-0.05, 0.95, 3], [1e-4, 2e-4, 1]])
    p = np.c_[a, np.ones(len(a))] @ h.T
    b = p[:, :2] / p[:, 2:]
    r = rigidity(a, b + rng.normal(0, 0.3, b.shape), "gric", threshold=1.0)
    assert r.model == "H" and r.score > 0.9


def test_gric_keeps_f_when_the_scene_has_depth():
    a, b, rng = _two_views(depth=(2, 8))
    r = rigidity(a, b + rng.normal(0, 0.3, b.shape), "gric", threshold=1.0)
    assert r.model == "F" and r.score > 0.9


@pytest.mark.parametrize("outliers", [0.0, 0.3, 0.7])
def test_guided_ransac_finds_the_inlier_ratio(outliers):
    # 32 draws from the confident half find the motion when most points are inliers; with 70 %
    # outliers they may miss it, but never report more rigidity than there is
    a, b, rng = _two_views(n=3000)
    out = rng.random(len(a)) < outliers
    b = b.copy()
    b[out] = rng.uniform(0, 256, (out.sum(), 2))
    conf = np.where(out, rng.uniform(0, 0.6, len(a)), rng.uniform(0.4, 1, len(a)))
    r = rigidity(a, b, "plain", 1.0, 32, sample="guided", max_points=256, confidence=conf)
    truth = 1 - out.mean()
    assert r.ok and r.score < truth + 0.06 and (outliers > 0.5 or r.score > truth - 0.06)


def test_guided_batch_scores_do_not_depend_on_the_batch():
    a, b, rng = _two_views(n=256)
    va = np.stack([a, a + 3, a * 0.9])
    vb = np.stack([b, rng.uniform(0, 256, b.shape), b])
    valid = np.ones((3, 256), bool)
    valid[2, 200:] = False  # a viewpoint with fewer points (padded)
    conf = rng.random((3, 256))
    together = guided_ransac_batch(va, vb, valid, conf, 1.0, 32, 0)[0]
    alone = [
        guided_ransac_batch(
            va[i : i + 1], vb[i : i + 1], valid[i : i + 1], conf[i : i + 1], 1.0, 32, 0
        )[0][0]
        for i in range(3)
    ]
    assert np.array_equal(together, alone)


def test_guided_ransac_reports_degenerate_input():
    line = np.c_[np.arange(50.0), np.arange(50.0)]
    r = rigidity(line, line + 1, "plain", sample="guided")
    assert not r.ok and r.score == 0.0


def test_stratified_subset_spreads_over_the_template():
    ys, xs = np.mgrid[0:100, 0:200]
    xy = np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5]
    idx = stratified_subset(xy, 256)
    assert 200 <= len(idx) <= 256 and len(set(idx)) == len(idx)
    counts, _, _ = np.histogram2d(xy[idx, 0], xy[idx, 1], bins=(4, 2))
    assert counts.min() > 0.6 * counts.mean()  # no region left out
    assert np.array_equal(stratified_subset(xy[:100], 256), np.arange(100))


def _nearest_per_cell(xy: np.ndarray, count: int) -> np.ndarray:
    """The stratified subset by its definition: grow a square grid's cell by 5 % (at most 20
    times) until at most ``count`` cells hold points; keep each cell's point nearest its centre
    (ties: the lower index); more cells than ``count`` after 20 tries: every k-th of them."""
    lo, cell = xy.min(0), np.sqrt(len(xy) / count)
    for attempt in range(20):
        key = np.floor((xy - lo) / cell).astype(int)
        best: dict = {}
        for i, (k, p) in enumerate(zip(map(tuple, key), xy, strict=True)):
            d = float((((np.array(k) + 0.5) * cell + lo - p) ** 2).sum())
            if k not in best or d < best[k][0]:
                best[k] = (d, i)
        chosen = np.array(sorted(i for _, i in best.values()))
        if len(chosen) <= count or attempt == 19:
            break
        cell *= 1.05
    if len(chosen) > count:
        order = np.array([i for _, (_, i) in sorted(best.items())])
        return np.sort(order[np.linspace(0, len(order), count, endpoint=False).astype(int)])
    return chosen


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stratified_subset_is_the_nearest_point_of_each_cell(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((60, 90), np.uint8)
    cv2.ellipse(
        mask,
        (45, 30),
        (int(rng.integers(10, 44)), int(rng.integers(8, 29))),
        float(rng.uniform(0, 180)),
        0,
        360,
        1,
        -1,
    )
    mask[rng.random(mask.shape) < 0.2 * seed] = 0  # holes
    ys, xs = np.nonzero(mask)
    xy = np.c_[xs + 0.5, ys + 0.5]
    for count in (8, 64, 256):
        assert np.array_equal(stratified_subset(xy, count), _nearest_per_cell(xy, count))


def test_paper_batch_is_the_single_viewpoint_test_and_independent_of_the_batch():
    # the paper's RANSAC over several viewpoints in one call: each viewpoint's score is what
    # rigidity() gives it alone, whatever shares the call (chunks, fewer points, a failure)
    a, b, rng = _two_views(n=2000)
    noisy = b.copy()
    noisy[:800] = rng.uniform(0, 256, (800, 2))
    pairs = [(a, b), (a, noisy), (a[:300], rng.uniform(0, 256, (300, 2))), (a[:5], b[:5])]
    pairs += [(a * 0.8, b)] * 3  # more than one chunk of PAPER_CHUNK viewpoints
    score, ok, _ = paper_ransac_batch(pairs, 1.0)
    alone = [rigidity(x, y, "plain", threshold=1.0) for x, y in pairs]
    assert ok.tolist() == [r.ok for r in alone] == [True, True, True, False, True, True, True]
    assert np.array_equal(score, [r.score for r in alone])
    assert score[0] > 0.95 and abs(score[1] - 0.6) < 0.05 and score[2] < 0.2
    assert np.array_equal(paper_ransac_batch(pairs[::-1], 1.0)[0], score[::-1])
