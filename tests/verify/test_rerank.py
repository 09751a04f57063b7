import numpy as np
import pytest

from flowverify.formats.coco import Detections
from flowverify.formats.scores import ScoreTable
from flowverify.verify import Criterion, passes, rerank, rerank_scores


def _table(name, values):
    return ScoreTable(name, f"{name}.json", np.asarray(values, dtype=float))


def test_pass_needs_one_viewpoint_passing_every_test():
    a = _table("a", [[0.95, 0.1], [0.95, 0.1], [0.5, 0.5]])
    b = _table("b", [[0.1, 0.95], [0.95, 0.1], [0.9, 0.9]])
    # row 0: each test passes on a different viewpoint only -> fail; row 1: viewpoint 0 passes both
    assert passes([Criterion(a, 0.9), Criterion(b, 0.9)]).tolist() == [False, True, False]


def test_threshold_is_strict_and_v1_broadcasts():
    a = _table("a", [[0.9, 0.91], [0.9, 0.9]])
    s = _table("simobj", [[0.0], [0.3]])
    assert passes([Criterion(a, 0.9)]).tolist() == [True, False]
    assert passes([Criterion(a, 0.9), Criterion(s, 0.0)]).tolist() == [False, False]
    with pytest.raises(ValueError, match="disagree on the number of viewpoints"):
        passes([Criterion(a, 0.5), Criterion(_table("c", [[1, 1, 1], [1, 1, 1]]), 0.5)])


def test_rerank_scores_order_and_ties():
    scores = np.array([0.9, 0.2, 0.2, 0.5, 0.9, 1e-20, 2e-20])
    passed = np.array([False, True, True, False, True, True, True])
    new = rerank_scores(scores, passed)
    # every passing detection above every failing one
    assert new[passed].min() > new[~passed].max()
    # detector order kept within each group, ties stay tied, tiny differences survive
    for group in (passed, ~passed):
        s, n = scores[group], new[group]
        assert np.array_equal(np.sign(s[:, None] - s[None]), np.sign(n[:, None] - n[None]))
    assert new.max() == 1.0 and new.min() > 0


def test_rerank_records_keep_everything():
    recs = [
        {"id": i, "image_id": 1, "category_id": 1, "bbox": [0, 0, 1, 1], "score": s, "extra": i}
        for i, s in enumerate([0.9, 0.5, 0.7])
    ]
    dets = Detections.from_records(recs)
    out = rerank(dets, [Criterion(_table("t", [[0.0], [1.0], [0.0]]), 0.5)])
    assert [r["id"] for r in out] == [0, 1, 2]  # nothing removed or reordered in the file
    assert [r["verified"] for r in out] == [False, True, False]
    assert [r["detector_score"] for r in out] == [0.9, 0.5, 0.7]
    assert out[1]["score"] > out[0]["score"] > out[2]["score"]
    assert [r["extra"] for r in out] == [0, 1, 2]
    again = rerank(Detections.from_records(out), [])
    assert [r["detector_score"] for r in again] == [
        0.9,
        0.5,
        0.7,
    ]  # the original survives a second pass


def test_one_per_image_keeps_each_objects_best_passing_detection():
    from flowverify.rule import one_per_image

    images = ["a", "a", "a", "a", "b", "a"]
    cats = np.array([1, 1, 2, 1, 1, 1])
    scores = np.array([0.5, 0.9, 0.4, 0.95, 0.3, 0.9])
    passed = np.array([True, True, True, False, True, True])
    kept = one_per_image(passed, images, cats, scores)
    # object 1 in image a: the 0.95 box fails, so the first 0.9 one (a tie, input order) stays
    assert kept.tolist() == [False, True, True, False, True, False]
    assert not one_per_image(np.zeros(6, bool), images, cats, scores).any()
    assert one_per_image(np.zeros(0, bool), [], np.zeros(0), np.zeros(0)).tolist() == []
