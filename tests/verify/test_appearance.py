"""FFeat, FTex and the FSame head: right correspondences score above wrong ones."""

import cv2
import numpy as np
import pytest

skimage_data = pytest.importorskip("skimage.data")
pytest.importorskip("torch")

from flowverify.match.api import FlowMatcher, FlowMatchNet  # noqa: E402
from flowverify.match.head import HEADS, VerificationHead, head_for  # noqa: E402
from flowverify.match.layout import (  # noqa: E402
    FEATURE_CHANNELS,
    FEATURE_DIM,
    HEAD_DIM,
)
from flowverify.verify.appearance import feature_score, texture_score  # noqa: E402
from flowverify.verify.head_training import best_viewpoint_scores, fit, shifted_box  # noqa: E402


def _photo(name, size=160):
    img = getattr(skimage_data, name)()
    img = img if img.ndim == 3 else np.repeat(img[..., None], 3, 2)
    return cv2.resize(img[..., :3], (size, size), interpolation=cv2.INTER_AREA)


def _grid(lo, hi):
    ys, xs = np.mgrid[lo:hi, lo:hi]
    return np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5].astype(np.float32)


def test_texture_score_identity_shuffled_and_flat():
    img = _photo("astronaut")
    xy = _grid(20, 140)
    assert texture_score(img, img, xy, xy) == pytest.approx(1.0, abs=1e-3)
    other = _photo("coffee")
    assert texture_score(img, other, xy, xy) < 0.65  # another photo at the same places
    flat = np.full_like(img, 120)
    assert texture_score(flat, img, xy, xy) == 0.5  # no template texture: no evidence
    # a half-resolution crop of the same photo (flow scaled by 0.5) still agrees
    half = cv2.resize(img, (80, 80), interpolation=cv2.INTER_AREA)
    assert texture_score(img, half, xy, xy * 0.5) > 0.85
    assert texture_score(img, img, xy, xy + 400) == 0.0  # everything mapped outside the crop


def test_feature_and_head_scores_prefer_the_right_object():
    matcher = FlowMatcher(FlowMatchNet.from_pretrained("flowmatchnet-s2c"))
    assert matcher.head is not None
    template = _photo("astronaut")
    mask = np.zeros(template.shape[:2], bool)
    mask[16:144, 16:144] = True
    rot = cv2.getRotationMatrix2D((80, 80), 10, 0.9)
    right = cv2.warpAffine(template, rot, (160, 160))
    wrong = _photo("coffee")
    prepared = [matcher.prepare(template, mask)]
    (m_right,) = matcher.match(prepared, right)
    (m_wrong,) = matcher.match(prepared, wrong)
    n = len(m_right.head.sample)
    assert m_right.head.features.shape == (n, FEATURE_DIM) and 200 <= n <= 256
    for stride in FEATURE_CHANNELS:
        assert feature_score(m_right.head.features, stride) > feature_score(
            m_wrong.head.features, stride
        )
    x = m_right.head.inputs
    assert x.shape == (n, HEAD_DIM) and np.isfinite(x).all()
    lab_t, lab_c = x[:, 177:180], x[:, 180:183]
    assert np.allclose(x[:, 183:], lab_t - lab_c)
    # the same colours on both sides where the flow is right: small differences
    assert np.median(np.abs(lab_t - lab_c)) < 0.1
    assert m_right.head.same.mean() > m_wrong.head.same.mean()


def test_head_fit_learns_a_separable_rule_with_multiple_instances():
    # positives: one of three viewpoints carries the signal (channel 0 high); negatives: none
    rng = np.random.default_rng(0)
    feats, labels = [], []
    for i in range(200):
        f = rng.normal(0, 1, (3, 16, HEAD_DIM)).astype(np.float16)
        f[..., 0] = -2
        if i % 2 == 0:
            f[rng.integers(3), :, 0] = 2
        feats.append(f)
        labels.append(i % 2 == 0)
    labels = np.array(labels)
    head = fit(feats, labels, seed=0, epochs=30, points=16)
    s = best_viewpoint_scores(head, feats)
    assert s[labels].min() > s[~labels].max()
    again = best_viewpoint_scores(fit(feats, labels, seed=0, epochs=30, points=16), feats)
    assert np.array_equal(s, again)  # seeded


def test_shipped_heads_load_with_their_weights(tmp_path):
    for weights in HEADS:
        assert isinstance(head_for(weights), VerificationHead)
    assert head_for("flowmatchnet-s2") is None  # no head for these weights
    head = VerificationHead()
    head.save(tmp_path / "h.pt", "flowmatchnet-s1", {"note": "test"})
    loaded, state = VerificationHead.load(tmp_path / "h.pt")
    assert state["flow_weights"] == "flowmatchnet-s1"
    x = np.random.default_rng(0).normal(size=(10, HEAD_DIM)).astype(np.float32)
    assert np.allclose(loaded.point_probabilities(x), head.point_probabilities(x))


def test_shifted_box_counts_as_wrong():
    rng = np.random.default_rng(0)
    from flowverify.geometry import iou_xywh as _iou

    for _ in range(20):
        box = [100.0, 80.0, 60.0, 90.0]
        s = shifted_box(box, 400, 300, rng)
        assert s is not None and 0.2 <= _iou(s, box) <= 0.45
        assert s[0] >= 0 and s[1] >= 0 and s[0] + s[2] <= 400 and s[1] + s[3] <= 300


def test_shipped_default_and_paper_configs(tmp_path):
    from flowverify.errors import InputError
    from flowverify.verify.checks import all_checks
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.verifier import Verifier

    paper = VerifyConfig.named("paper")
    assert paper == VerifyConfig()
    assert {t: paper.threshold(t) for t in ("FColor", "FRigid", "FPrec", "FRec")} == {
        "FColor": 0.5,
        "FRigid": 0.9,
        "FPrec": 0.9,
        "FRec": 0.3,
    }
    assert paper.threshold("FSame") is None  # beyond the paper: not in its rule
    shipped = VerifyConfig.named(None)
    assert shipped == VerifyConfig.named("default") == VerifyConfig.shipped()
    assert shipped.weights == "flowmatchnet-s2c"
    assert shipped.decision == "absolute-2026" and not shipped.thresholds
    rule = VerifyConfig.named("pass-rule")
    assert rule == VerifyConfig.shipped_pass_rule() and rule.decision == "paper"
    assert set(rule.thresholds) <= set(all_checks()) and rule.one_per_image
    # the matchers without a verification head get the shipped pass rule
    assert VerifyConfig.shipped("sift") == rule == VerifyConfig.named(None, "xfeat")
    # a user's file overrides the shipped settings, test by test
    f = tmp_path / "mine.json"
    f.write_text('{"decision": "paper", "thresholds": {"FColor": 0.7}}')
    mine = VerifyConfig.named(str(f))
    assert mine.threshold("FColor") == 0.7 and mine.weights == shipped.weights
    # thresholds over a decision that does not read them: an error naming both
    f.write_text('{"thresholds": {"FColor": 0.7}}')
    with pytest.raises(InputError, match="'thresholds' are given but 'decision' is"):
        VerifyConfig.named(str(f))
    f.write_text('{"thresholds": {"FColour": 0.7}}')
    with pytest.raises(InputError, match="unknown tests"):
        VerifyConfig.named(str(f))
    # FSame in the rule needs weights with a head
    with pytest.raises(InputError, match="verification head"):
        Verifier({}, "flowmatchnet", VerifyConfig(thresholds={"FSame": 0.5}), "flowmatchnet-s1")
    v = Verifier({}, "flowmatchnet", VerifyConfig(), "flowmatchnet-s1")
    assert "FSame" not in v.tests and "FFeat" in v.tests
    assert set(v.thresholds) == {"SimObj", "FColor", "FRigid", "FPrec", "FRec"}


def test_texture_score_does_not_depend_on_where_the_object_lies_in_the_template():
    # FTex works on the points' bounding box (plus the blurs' reach): the same photo in the
    # middle of a wide empty canvas gives the same score
    img = _photo("astronaut")
    rng = np.random.default_rng(0)
    xy = _grid(40, 100)
    for crop, to in ((img, xy + rng.normal(0, 1.5, xy.shape)), (img[::2, ::2], xy * 0.5)):
        to = to.astype(np.float32)
        base = texture_score(img, crop, xy, to)
        canvas = np.zeros((400, 500, 3), np.uint8)
        canvas[100:260, 150:310] = img
        moved = texture_score(canvas, crop, xy + np.float32([150, 100]), to)
        assert 0.5 < base < 1 and moved == pytest.approx(base, abs=1e-6)


def test_texture_batch_and_spread_equal_the_plain_computation():
    from flowverify.verify.appearance import _spread
    from flowverify.verify.checks import ViewInputs, check

    rng = np.random.default_rng(4)
    xy = rng.normal(50, [20, 7], (3000, 2))
    cov = np.cov(xy.T)
    assert _spread(xy) == pytest.approx(np.linalg.det(cov), rel=1e-12)
    # FTex of several viewpoints in one call (the crop's gray levels shared): each viewpoint's
    # own score, whether or not some points fall outside the crop
    img, crop = _photo("astronaut"), _photo("coffee", 120)
    grid = _grid(20, 140)

    class M:  # the two attributes FTex reads of a Matches
        def __init__(self, t, c):
            self.template_xy, self.crop_xy = t, c

    flows = [grid * 0.7, grid * 0.9 - 5, (grid + rng.normal(0, 3, grid.shape)).astype(np.float32)]
    views = [ViewInputs(img, crop, None, matches=M(grid, f)) for f in flows]
    got = check("FTex").many(views)
    assert got == [texture_score(img, crop, grid, f) for f in flows]
    assert len(set(got)) == 3
