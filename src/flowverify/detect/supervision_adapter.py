"""Bring your own detector through ``supervision`` (optional extra ``.[supervision]``).

``to_supervision(records)`` turns COCO result records of one image into ``sv.Detections``
(xyxy boxes, ``confidence``, ``class_id`` = category id, ``data["id"]``); ``from_supervision(
detections, image_id)`` turns any ``sv.Detections`` with ``class_id`` and ``confidence`` back
into COCO result records that every ``--dets`` option reads.
"""

from __future__ import annotations

import numpy as np

from flowverify.errors import InputError


def _sv():
    try:
        import supervision as sv
    except ImportError as exc:
        raise InputError('the supervision adapter needs: pip install -e ".[supervision]"') from exc
    return sv


def to_supervision(records: list[dict]):
    sv = _sv()
    boxes = np.array([r["bbox"] for r in records], dtype=np.float64).reshape(-1, 4)
    boxes[:, 2:] += boxes[:, :2]
    data = {"id": np.array([r.get("id", i) for i, r in enumerate(records)])}
    return sv.Detections(
        xyxy=boxes,
        confidence=np.array([r["score"] for r in records], dtype=np.float64),
        class_id=np.array([r["category_id"] for r in records], dtype=int),
        data=data,
    )


def from_supervision(detections, image_id, start_id: int = 1) -> list[dict]:
    if detections.class_id is None or detections.confidence is None:
        raise InputError("sv.Detections need class_id (the object id) and confidence (the score)")
    xyxy = np.asarray(detections.xyxy, dtype=np.float64)
    if not np.isfinite(xyxy).all() or not np.isfinite(detections.confidence).all():
        raise InputError("sv.Detections hold NaN or infinite boxes or scores")
    ids = detections.data.get("id") if detections.data else None
    return [
        {
            "id": int(ids[i]) if ids is not None else start_id + i,
            "image_id": image_id,
            "category_id": int(detections.class_id[i]),
            "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)],
            "score": float(detections.confidence[i]),
        }
        for i, (x0, y0, x1, y1) in enumerate(xyxy)
    ]
