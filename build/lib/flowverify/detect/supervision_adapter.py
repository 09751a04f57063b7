"""Bring your own detector through ``supervision`` (optional extra ``.[supervision]``).

``to_supervision(dets)`` turns :class:`flowverify.formats.coco.Detections` into
``sv.Detections`` (xyxy boxes, ``confidence``, ``class_id`` = category id, ``data["id"]``);
``from_supervision(detections, image_id)`` turns any ``sv.Detections`` with ``class_id`` and
``confidence`` back into ``Detections`` of one image (``to_records()`` gives the file records).
"""

from __future__ import annotations

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.geometry import xyxy_to_xywh


def _sv():
    try:
        import supervision as sv
    except ImportError as exc:
        raise InputError('the supervision adapter needs: pip install -e ".[supervision]"') from exc
    return sv


def to_supervision(dets: Detections):
    sv = _sv()
    return sv.Detections(
        xyxy=dets.xyxy,
        confidence=dets.scores.copy(),
        class_id=dets.category_ids.astype(int),
        data={"id": np.array(dets.ids)},
    )


def from_supervision(detections, image_id, start_id: int = 1) -> Detections:
    if detections.class_id is None or detections.confidence is None:
        raise InputError("sv.Detections need class_id (the object id) and confidence (the score)")
    xyxy = np.asarray(detections.xyxy, dtype=np.float64)
    if not np.isfinite(xyxy).all() or not np.isfinite(detections.confidence).all():
        raise InputError("sv.Detections hold NaN or infinite boxes or scores")
    ids = detections.data.get("id") if detections.data else None
    records = [
        {
            "id": int(ids[i]) if ids is not None else start_id + i,
            "image_id": image_id,
            "category_id": int(detections.class_id[i]),
            "bbox": box.tolist(),
            "score": float(detections.confidence[i]),
        }
        for i, box in enumerate(xyxy_to_xywh(xyxy))
    ]
    return Detections.from_records(records, "<supervision>")
