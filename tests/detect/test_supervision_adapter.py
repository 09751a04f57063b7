"""The supervision adapter round-trips COCO results and refuses what it cannot convert."""

from __future__ import annotations

import numpy as np
import pytest

sv = pytest.importorskip("supervision")

from flowverify.detect.supervision_adapter import from_supervision, to_supervision  # noqa: E402
from flowverify.errors import InputError  # noqa: E402
from flowverify.formats.coco import Detections  # noqa: E402


def test_round_trip_keeps_every_field():
    records = [
        {
            "id": 7,
            "image_id": "a",
            "category_id": 3,
            "bbox": [10.0, 20.0, 30.0, 40.0],
            "score": 0.9,
        },
        {"id": 9, "image_id": "a", "category_id": 5, "bbox": [0.5, 1.5, 2.0, 3.0], "score": 0.1},
    ]
    d = to_supervision(Detections.from_records(records))
    np.testing.assert_allclose(d.xyxy[0], [10, 20, 40, 60])
    back = from_supervision(d, "a")
    assert back.to_records() == records


def test_foreign_detections_without_scores_are_refused():
    d = sv.Detections(xyxy=np.array([[0.0, 0.0, 5.0, 5.0]]), class_id=np.array([1]))
    with pytest.raises(InputError, match="confidence"):
        from_supervision(d, "x")
    d = sv.Detections(
        xyxy=np.array([[0.0, 1.0, 5.0, 5.0]]), class_id=np.array([1]), confidence=np.array([np.nan])
    )
    with pytest.raises(InputError, match="NaN"):
        from_supervision(d, "x")
