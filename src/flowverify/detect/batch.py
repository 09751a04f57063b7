"""Detect over a COCO images file: every readable image, unique detection ids; unreadable
images are reported, not fatal."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from flowverify.detect.api import Detector
from flowverify.errors import InputError
from flowverify.io import read_image


def detect_images(
    detector: Detector, images: list[dict], root: str | Path, progress: bool = True
) -> tuple[list[dict], list[tuple], float]:
    """COCO result records (with ``image_id`` and a unique ``id``), the skipped images
    ``[(image_id, reason)]`` and the mean seconds per detected image."""
    records, skipped = [], []
    t0, done = time.perf_counter(), 0
    for k, img in enumerate(images, 1):
        try:
            dets = detector.detect(read_image(Path(root) / img["file_name"]), image_id=img["id"])
        except InputError as exc:
            skipped.append((img["id"], str(exc)))
            continue
        done += 1
        records += dets.to_records(id=range(len(records) + 1, len(records) + len(dets) + 1))
        if progress:
            rate = k / max(time.perf_counter() - t0, 1e-9)
            print(
                f"\rdetect: {k}/{len(images)} images ({rate:.2f} images/s)",
                end="",
                file=sys.stderr,
                flush=True,
            )
    if progress and images:  # also when the last image was skipped
        print(file=sys.stderr)
    return records, skipped, (time.perf_counter() - t0) / max(done, 1)
