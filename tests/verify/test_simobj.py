import json

import numpy as np
import pytest

from flowverify.formats.coco import Detections
from flowverify.verify import SimObjConfig, simobj_scores


def _dets(rows):
    return Detections.from_records(
        [
            {"id": i, "image_id": img, "category_id": c, "bbox": b, "score": s}
            for i, (img, c, b, s) in enumerate(rows)
        ]
    )


@pytest.mark.parametrize(
    ("rows", "expected"),
    [
        # alone in its image: the detector score (published convention)
        ([("a", 1, [0, 0, 10, 10], 0.7)], [0.7]),
        # same box, another object with lower score: difference; the lower one gets 0
        ([("a", 1, [0, 0, 10, 10], 0.7), ("a", 2, [0, 0, 10, 10], 0.5)], [pytest.approx(0.2), 0.0]),
        # same object twice is no competitor
        ([("a", 1, [0, 0, 10, 10], 0.7), ("a", 1, [0, 0, 10, 10], 0.5)], [0.7, 0.5]),
        # another image is no competitor
        ([("a", 1, [0, 0, 10, 10], 0.7), ("b", 2, [0, 0, 10, 10], 0.5)], [0.7, 0.5]),
        # disjoint boxes are no competitors
        ([("a", 1, [0, 0, 10, 10], 0.7), ("a", 2, [50, 50, 10, 10], 0.5)], [0.7, 0.5]),
        # the minimum over competitors
        (
            [
                ("a", 1, [0, 0, 10, 10], 0.9),
                ("a", 2, [0, 0, 10, 10], 0.5),
                ("a", 3, [1, 0, 10, 10], 0.8),
            ],
            [pytest.approx(0.1), 0.0, 0.0],
        ),
    ],
)
def test_cases(rows, expected):
    assert simobj_scores(_dets(rows)).tolist() == expected


def test_isolated_one_and_overlap_threshold():
    # boxes [0,0,10,10] and [5,0,10,10]: pixel-convention IoU = 66/(121+121-66) = 0.375
    rows = [("a", 1, [0, 0, 10, 10], 0.7), ("a", 2, [5, 0, 10, 10], 0.5)]
    assert simobj_scores(_dets(rows), SimObjConfig(iou=0.5, isolated="one")).tolist() == [1.0, 1.0]
    assert simobj_scores(_dets(rows), SimObjConfig(iou=0.37)).tolist() == [pytest.approx(0.2), 0.0]
    with pytest.raises(ValueError):
        SimObjConfig(isolated="zero")


def test_equals_published_simobj_exactly(wrgbd):
    from flowverify.formats import load_detections

    dets = load_detections(wrgbd / "TDID_RGBD_OUT_030.json")
    ours = simobj_scores(dets)
    published = {r["id"]: r["scores"] for r in json.loads((wrgbd / "SimObj_0.5.json").read_text())}
    assert len(published) == len(dets)
    mismatched = [d for i, d in enumerate(dets.ids) if published[d] != [float(ours[i])] * 15]
    assert mismatched == []
    assert np.count_nonzero(ours == 0.0) > 10000  # the check is not vacuous: most are zero
