"""Detect over a COCO images file: every readable image, unique detection ids; unreadable
images are reported, not fatal."""

from __future__ import annotations

import time
from pathlib import Path

from flowverify.detect.api import Detector
from flowverify.errors import InputError
from flowverify.io import read_image
from flowverify.progress import bar


def detect_images(
    detector: Detector,
    images: list[dict],
    root: str | Path,
    progress: bool = True,
    object_ids: list[int] | None = None,
) -> tuple[list[dict], list[tuple], float]:
    """COCO result records (with ``image_id`` and a unique ``id``) of the enrolled objects (or
    ``object_ids``), the skipped images ``[(image_id, reason)]`` and the mean seconds per
    detected image."""
    records, skipped = [], []
    t0, done = time.perf_counter(), 0
    for img in bar(images, desc="detect", unit="images", enabled=progress):
        try:
            rgb = read_image(Path(root) / img["file_name"])
            dets = detector.detect(rgb, object_ids, image_id=img["id"])
        except InputError as exc:
            skipped.append((img["id"], str(exc)))
            continue
        done += 1
        records += dets.to_records(id=range(len(records) + 1, len(records) + len(dets) + 1))
    return records, skipped, (time.perf_counter() - t0) / max(done, 1)
