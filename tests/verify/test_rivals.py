"""FRival: rivals chosen from the templates, the score against the best rival, the verifier's use."""

import cv2
import numpy as np
import pytest

from flowverify.match.matches import HeadPoints, Matches
from flowverify.verify.checks import ViewInputs, check
from flowverify.verify.rivals import choose_rivals, rival_score


def test_rivals_are_the_most_similar_other_objects():
    e = np.eye(4)
    desc = {
        1: e[[0]],
        2: np.array([[0.9, 0.1, 0, 0], [0, 0, 1, 0]]),  # one viewpoint close to object 1
        3: e[[2]],
        4: e[[3]],
    }
    desc = {k: v / np.linalg.norm(v, axis=1, keepdims=True) for k, v in desc.items()}
    got = choose_rivals(desc, k=1)
    assert got == {1: (2,), 2: (3,), 3: (2,), 4: (1,)}  # 4 is like none: ties go to the lowest id
    assert choose_rivals(desc, k=2)[1] == (2, 3)
    assert choose_rivals({7: e[[0]]}) == {7: ()}  # a single object has no rival


def test_rival_score_is_the_margin_over_the_best_rival():
    assert rival_score(0.8, 0.8) == 0.5
    assert rival_score(0.9, 0.3) == pytest.approx(0.8)
    assert rival_score(0.2, 0.9) == pytest.approx(0.15)
    m = Matches(np.zeros((3, 2)), np.zeros((3, 2)), None, 4, _head(np.array([0.6, 0.8, 1.0])))
    rival = Matches(np.zeros((2, 2)), np.zeros((2, 2)), None, 4, _head(np.array([0.3, 0.5])))
    view = ViewInputs(None, None, None, matches=m, rivals=lambda: [[rival]])
    assert check("FRival").score(view) == pytest.approx(0.7)  # R = 0.4, own FSame 0.8
    assert check("FRival").many([view, view]) == [pytest.approx(0.7)] * 2
    alone = ViewInputs(None, None, None, matches=m, rivals=lambda: [])  # no rival: R = 0
    assert check("FRival").score(alone) == pytest.approx(0.9)


def _photo(name, size=160):
    skimage_data = pytest.importorskip("skimage.data")
    img = getattr(skimage_data, name)()
    img = img if img.ndim == 3 else np.repeat(img[..., None], 3, 2)
    return cv2.resize(img[..., :3], (size, size), interpolation=cv2.INTER_AREA)


def _head(same: np.ndarray) -> HeadPoints:
    """Head points carrying only the head's per-point probabilities (what FSame reads)."""
    return HeadPoints(np.arange(len(same)), np.zeros((len(same), 0)), same=same)


def _look_alikes():
    """A square mask, three photos, and the first one tinted: its look-alike."""
    mask = np.zeros((160, 160), bool)
    mask[16:144, 16:144] = True
    astronaut, coffee, chelsea = _photo("astronaut"), _photo("coffee"), _photo("chelsea")
    tinted = np.clip(astronaut.astype(int) * [1.0, 0.8, 0.6], 0, 255).astype(np.uint8)
    return mask, astronaut, tinted, coffee, chelsea


def test_the_verifier_scores_frival_against_the_enrolled_look_alike():
    pytest.importorskip("torch")
    from flowverify.formats.coco import Detections
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.objects import EnrolledObject
    from flowverify.verify.verifier import Verifier

    mask, astronaut, tinted, coffee, chelsea = _look_alikes()
    photos = {1: astronaut, 2: tinted, 3: coffee, 4: chelsea}
    objects = {c: EnrolledObject(c, f"o{c}", [p], [mask]) for c, p in photos.items()}
    rule = VerifyConfig.from_dict({"thresholds": {"FRival": 0.5}}, VerifyConfig.shipped_pass_rule())
    scores = Verifier(objects, "flowmatchnet", rule, all_scores=True)
    verdicts = Verifier(objects, "flowmatchnet", rule)
    rivals = scores.rivals()
    assert rivals[1][0] == 2 and rivals[2][0] == 1  # the tinted copy is the nearest object
    assert len(rivals[3]) == 2 and 3 not in rivals[3]
    scene = np.full((400, 600, 3), 90, np.uint8)
    scene[40:200, 40:200] = astronaut
    scene[40:200, 300:460] = tinted
    box_a, box_t = [40, 40, 160, 160], [300, 40, 160, 160]
    records = [
        {"image_id": 1, "bbox": box_a, "category_id": 1, "score": 0.9},  # right
        {"image_id": 1, "bbox": box_t, "category_id": 1, "score": 0.8},  # the look-alike
    ]
    dets = Detections.from_records(records)
    full = scores.verify(scene, dets)
    right, wrong = (max(v.scores["FRival"]) for v in full)
    assert right > 0.5 > wrong
    assert all(0 <= x <= 1 for v in full for x in v.scores["FRival"])
    # FRival is FSame against the rival's best FSame: the same R for every viewpoint
    same = np.array(full[0].scores["FSame"])
    r = same - 2 * (np.array(full[0].scores["FRival"]) - 0.5)
    assert np.allclose(r, r[0])
    # verdict mode: the same verdicts, and the rivals are only matched when FRival is reached
    assert [v.passed for v in verdicts.verify(scene, dets)] == [v.passed for v in full]
    assert verdicts.times["#FRival"] <= scores.times["#FRival"]


def test_a_negative_joins_the_rivals_and_refuses_its_look_alike():
    pytest.importorskip("torch")
    from flowverify.formats.coco import Detections
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.objects import EnrolledObject
    from flowverify.verify.verifier import Verifier

    mask, astronaut, tinted, coffee, chelsea = _look_alikes()
    positives = {
        c: EnrolledObject(c, f"o{c}", [p], [mask])
        for c, p in {1: astronaut, 3: coffee, 4: chelsea}.items()
    }
    gallery = {**positives, 2: EnrolledObject(2, "tinted", [tinted], [mask], negative=True)}
    rule = VerifyConfig.from_dict({"thresholds": {"FRival": 0.5}}, VerifyConfig.shipped_pass_rule())
    scene = np.full((400, 600, 3), 90, np.uint8)
    scene[40:200, 300:460] = tinted
    records = [
        {"image_id": 1, "bbox": [300, 40, 160, 160], "category_id": 1, "score": 0.9},  # wrong
        {"image_id": 1, "bbox": [300, 40, 160, 160], "category_id": 2, "score": 0.8},  # negative
    ]
    dets = Detections.from_records(records)
    without = Verifier(positives, "flowmatchnet", rule, all_scores=True)
    with_negative = Verifier(gallery, "flowmatchnet", rule, all_scores=True)
    rivals = with_negative.rivals()
    assert rivals[1][0] == 2 and 2 not in rivals  # a negative is a rival, never has rivals
    assert 2 not in without.rivals()[1]
    # the unenrolled look-alike passes FRival; once it is a negative, it does not
    alone = without.verify(scene, dets.select(np.array([0])))[0]
    found = with_negative.verify(scene, dets)
    assert max(alone.scores["FRival"]) > 0.5 > max(found[0].scores["FRival"])
    assert alone.passed and not found[0].passed
    # a detection of the negative itself is refused, unverified, saying why
    assert not found[1].passed and not found[1].verified
    assert found[1].reasons == ["object 2 is a negative (distractor) object"]
    # as extra rivals: the object's rivals among the positive objects, then the negatives
    extra = VerifyConfig.from_dict({"negative_rivals": 1}, rule)
    beyond = with_negative.variant(extra).rivals()  # (chosen again: not the shared places)
    assert sorted(beyond[1][:2]) == [3, 4] and beyond[1][2:] == (2,)
    assert with_negative.rivals() == rivals


def test_frival_compares_the_object_and_its_rivals_at_the_same_level():
    # a viewpoint with a coarse level is compared there, as coarse rivals are
    own = Matches(np.zeros((2, 2)), np.zeros((2, 2)), None, 16, _head(np.array([0.5, 0.7])))
    m = Matches(np.zeros((3, 2)), np.zeros((3, 2)), None, 4, _head(np.array([0.9] * 3)), own)
    rival = Matches(np.zeros((2, 2)), np.zeros((2, 2)), None, 16, _head(np.array([0.4, 0.4])))
    view = ViewInputs(None, None, None, matches=m, rivals=lambda: [[rival]])
    assert check("FRival").score(view) == pytest.approx(0.6)  # coarse 0.6 against 0.4
    assert check("FSame").score(view) == pytest.approx(0.9)  # FSame stays the refined level's


def test_the_look_alike_fails_frival_when_no_rival_viewpoint_is_refined():
    # the rivals' coarse passes against the object's coarse level: the exact look-alike (the
    # rival's own template) is refused as it is with every pass refined
    pytest.importorskip("torch")
    from flowverify.formats.coco import Detections
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.objects import EnrolledObject
    from flowverify.verify.verifier import Verifier

    mask, astronaut, tinted, coffee, chelsea = _look_alikes()
    photos = {1: astronaut, 2: tinted, 3: coffee, 4: chelsea}
    objects = {c: EnrolledObject(c, f"o{c}", [p], [mask]) for c, p in photos.items()}
    scene = np.full((400, 600, 3), 90, np.uint8)
    scene[40:200, 40:200] = astronaut
    scene[40:200, 300:460] = tinted
    records = [
        {"image_id": 1, "bbox": [40, 40, 160, 160], "category_id": 1, "score": 0.9},  # right
        {"image_id": 1, "bbox": [300, 40, 160, 160], "category_id": 1, "score": 0.8},  # look-alike
    ]
    dets = Detections.from_records(records)
    for layer in ({"rival_refine_top_k": 0}, {"rival_refine_top_k": 0, "rival_top_k": 1}):
        config = VerifyConfig.from_dict(layer, VerifyConfig.shipped())
        found = Verifier(objects, "flowmatchnet", config, all_scores=True).verify(scene, dets)
        right, wrong = (max(v.scores["FRival"]) for v in found)
        assert right > 0.5 > wrong, layer
