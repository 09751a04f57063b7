"""The one detection type: views keep records, ids and columns aligned."""

import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.formats import Detections

RECORDS = [
    {"id": 10, "image_id": "a", "category_id": 1, "bbox": [0, 0, 10, 20], "score": 0.9, "x": 1},
    {"id": 11, "image_id": "b", "category_id": 2, "bbox": [5, 5, 2, 2], "score": 0.3},
    {"id": 12, "image_id": "a", "category_id": 1, "bbox": [1.5, 2.5, 3, 4], "score": 0.6},
]


def test_select_and_for_image_keep_every_column_aligned():
    dets = Detections.from_records(RECORDS)
    a = dets.for_image("a")
    assert a.ids == [10, 12] and a.image_ids == ["a", "a"]
    np.testing.assert_array_equal(a.scores, [0.9, 0.6])
    np.testing.assert_array_equal(a.boxes_xywh[1], [1.5, 2.5, 3, 4])
    assert a.index == {10: 0, 12: 1} and a.records[0]["x"] == 1
    picked = dets.select(np.array([False, True, True]))
    assert picked.ids == [11, 12] and list(picked.category_ids) == [2, 1]
    assert dets.select([2, 0]).ids == [12, 10]  # in the order asked
    assert len(dets.select([])) == 0 and len(dets.for_image("nowhere")) == 0
    assert dets.by_image() == {"a": [0, 2], "b": [1]}


def test_xyxy_and_records_round_trip():
    dets = Detections.from_records(RECORDS)
    np.testing.assert_array_equal(dets.xyxy[2], [1.5, 2.5, 4.5, 6.5])
    out = dets.select([2]).to_records(score=np.array([0.25]))
    assert out == [dict(RECORDS[2], score=0.25)] and RECORDS[2]["score"] == 0.6
    again = Detections.from_records(dets.to_records())
    assert again.ids == dets.ids and (again.boxes_xywh == dets.boxes_xywh).all()


def test_records_without_ids_get_their_positions():
    dets = Detections.from_records([{k: v for k, v in r.items() if k != "id"} for r in RECORDS])
    assert dets.ids_assigned and dets.for_image("a").ids == [0, 2]
    assert [r["id"] for r in dets.for_image("a").to_records()] == [0, 2]


def test_bad_records_are_refused():
    with pytest.raises(InputError, match="width and height"):
        Detections.from_records([dict(RECORDS[0], bbox=[0, 0, 0, 5])])
