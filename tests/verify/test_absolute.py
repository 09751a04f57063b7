"""``absolute-2026``, metamorphic: a box's probability and verdict are the same alone, among the
detector's other boxes and beside its own shifted copies (which de-duplication marks, never
refuses); ``relative-2026`` is not, which is why it is not the default."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("skimage.data")
pytest.importorskip("torch")

from flowverify.errors import InputError
from flowverify.formats import Detections
from flowverify.formats.templates import load_templates
from flowverify.verify.config import VerifyConfig
from flowverify.verify.objects import load_objects
from flowverify.verify.probability import Combiner
from flowverify.verify.verifier import Verifier

from worlds import verify_world

# raw evidence of the box itself: FSame high and FRival above its rivals' on the true box
MODEL = Combiner(("FSame", "FRival"), (3.0, 3.0), 0.0, (0.45, 0.5), (0.1, 0.1), 0.5)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root, dets = verify_world(tmp_path_factory.mktemp("world"))
    objects = load_objects(load_templates(root / "objects.json"), root)
    scene = cv2.cvtColor(cv2.imread(str(root / "scene.png")), cv2.COLOR_BGR2RGB)
    path = root / "absolute.json"
    path.write_text(json.dumps(MODEL.to_json()))
    layer = {"decision": "absolute-2026", "decisions": {"absolute-2026": {"combiner": str(path)}}}
    config = VerifyConfig.from_dict({**layer, "one_per_image": True}, VerifyConfig.shipped())
    verifier = Verifier(objects, "flowmatchnet", config)
    return verifier, scene, dets[:3]  # the true box, a wrong object's, a background box


def _shifted(record: dict, dx: float, dy: float, k: int) -> dict:
    x, y, w, h = record["bbox"]
    return {**record, "id": 100 + k, "bbox": [x + dx, y + dy, w, h], "score": 0.3 + 0.01 * k}


def test_a_box_alone_gets_what_it_gets_among_the_others_and_its_copies(run):
    verifier, scene, dets = run
    among = verifier.verify(scene, Detections.from_records(dets))
    copies = [_shifted(dets[0], dx, dy, k) for k, (dx, dy) in enumerate([(4, 0), (0, -5), (3, 3)])]
    crowd = verifier.verify(scene, Detections.from_records([*dets, *copies]))
    for i, record in enumerate(dets):
        alone = verifier.verify(scene, Detections.from_records([record]))[0]
        assert alone.probability == among[i].probability == crowd[i].probability
        assert alone.passed == among[i].passed  # (no other box of its object: no duplicate)
    # the true box alone is accepted: its own evidence is enough
    true = verifier.verify(scene, Detections.from_records(dets[:1]))[0]
    assert true.passed and true.probability > 0.5
    assert not among[1].passed and not among[2].passed  # the wrong object, the background
    # its shifted copies keep their own probabilities; of the object's passing boxes the most
    # probable is accepted and the others are marked duplicates of it, not refused
    boxes = [0, *range(len(dets), len(dets) + len(copies))]
    own = [verifier.verify(scene, Detections.from_records([r]))[0] for r in [dets[0], *copies]]
    assert [crowd[i].probability for i in boxes] == [v.probability for v in own]
    passing = [i for i, v in zip(boxes, own, strict=True) if v.passed]
    best = max(passing, key=lambda i: crowd[i].probability)
    assert crowd[best].passed
    for i in passing:
        if i != best:
            assert not crowd[i].passed and crowd[i].reasons[-1].startswith("duplicate: object 1")


def test_the_relative_probability_moves_with_the_other_boxes(run):
    verifier, scene, dets = run
    relative = verifier.variant(
        VerifyConfig.from_dict({"decision": "relative-2026"}, VerifyConfig.shipped())
    )
    alone = relative.verify(scene, Detections.from_records(dets[:1]))[0].probability
    among = relative.verify(scene, Detections.from_records(dets))[0].probability
    assert alone != among  # what absolute-2026 is built not to do


def test_a_combiner_with_relative_features_is_refused(run, tmp_path):
    verifier, _, _ = run
    relative = Combiner(("FSame@scene",), (1.0,), 0.0, (0.0,), (1.0,))
    path = tmp_path / "relative.json"
    path.write_text(json.dumps(relative.to_json()))
    layer = {"decision": "absolute-2026", "decisions": {"absolute-2026": {"combiner": str(path)}}}
    with pytest.raises(InputError, match="reads no feature relative"):
        verifier.variant(VerifyConfig.from_dict(layer, VerifyConfig.shipped()))


def test_the_shipped_absolute_combiner_reads_the_box_alone():
    from flowverify.verify.decisions.absolute import Absolute

    for model in (Absolute.model("shipped"), Absolute.claim_model("shipped")):
        assert not model.relative
        assert not {"detector", "SimObj"} & set(model.names)  # any detector's box, a claim alone
        assert 0.5 <= model.min_probability < 1 and model.made_by and model.fitted_on
        assert np.all(np.isfinite(model.weights))
    assert not {"FFit", "FRec", "FPrec"} & set(Absolute.claim_model("shipped").names)


def test_a_whole_photo_box_is_a_claim_judged_without_box_fit(run):
    verifier, scene, dets = run
    h, w = scene.shape[:2]
    claim = {**dets[0], "bbox": [0.0, 0.0, float(w), float(h)]}
    v = verifier.verify(scene, Detections.from_records([claim]))[0]
    claims = verifier.decision.claims
    x = np.array([[max(v.scores[t]) for t in claims.names]])
    assert v.probability == pytest.approx(float(claims.probability(x)[0]))


def _with(verifier, **cascade):
    """``verifier`` with absolute-2026's settings ``cascade`` over its own."""
    layer = {
        "decisions": {"absolute-2026": {**verifier.config.decisions["absolute-2026"], **cascade}}
    }
    return verifier.variant(VerifyConfig.from_dict(layer, verifier.config))


def test_the_cascade_skips_only_rival_passes_that_could_not_lift_a_box(run):
    """Verdict mode leaves out the rivals' passes of a box whose probability, with FRival at its
    bound (no rival at all), is at most ``cascade_below``; everything else is what scoring every
    check gives, and the bound is a true bound."""
    from flowverify.verify.decisions.absolute import Absolute
    from flowverify.verify.probability import best_viewpoint_scores

    verifier, scene, dets = run
    verifier = verifier.variant(VerifyConfig.shipped())  # (the shipped combiner and cascade)
    boxes = Detections.from_records(dets)
    rival_passes = []
    match = verifier.backend.match

    def counted(prepared, crop, **kwargs):
        rival_passes.append(bool(kwargs.get("rival")))
        return match(prepared, crop, **kwargs)

    verifier.backend.match = counted
    try:
        full = verifier.variant(all_scores=True).verify(scene, boxes)
        n_full = sum(rival_passes)
        rival_passes.clear()
        fast = verifier.verify(scene, boxes)
        n_fast = sum(rival_passes)
        rival_passes.clear()
        off = _with(verifier, cascade_below=None).verify(scene, boxes)
        n_off = sum(rival_passes)
    finally:
        verifier.backend.match = match
    bounded = [i for i, v in enumerate(fast) if v.bounded]
    assert bounded and len(bounded) < len(fast)  # the background box, not the true one
    per_box = n_full // len(fast)  # (one pass per rival, every box has as many)
    assert per_box >= 1 and n_fast == n_full - per_box * len(bounded) and n_off == n_full
    for f, s, o in zip(fast, full, off, strict=True):
        assert f.passed == s.passed == o.passed
        assert o.probability == pytest.approx(s.probability, abs=1e-12) and not o.bounded
        if f.bounded:
            assert f.bounded == ("FRival",) and s.probability <= f.probability <= 0.01
            assert np.all(np.array(f.scores["FRival"]) >= np.array(s.scores["FRival"]))
            assert "at most" in f.reasons[0] and "FRival not scored" in f.reasons[0]
        else:
            assert f.probability == pytest.approx(s.probability, abs=1e-12)
    # from score files (every real score), the experiments' tables give what verify gave
    model = verifier.decision.combiner
    tables = {t: np.array([v.scores[t] for v in full]) for t in model.checks}
    p, _ = Absolute.on_tables(model, best_viewpoint_scores(tables), boxes)
    assert p == pytest.approx([v.probability for v in fast], abs=1e-12)


def test_the_cascade_is_off_where_fsame_does_not_bound_frival(run):
    verifier = run[0]
    coarse = verifier.variant(VerifyConfig.from_dict({"rival_refine_top_k": 0}, verifier.config))
    assert coarse.decision.cascade_below is None
    assert verifier.decision.cascade_below == 0.01
    with pytest.raises(InputError, match="cascade_below"):
        _with(verifier, cascade_below=1.5)
