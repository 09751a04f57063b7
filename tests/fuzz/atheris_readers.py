"""Atheris (libFuzzer) target for the JSON and image readers: coverage-guided bytes into every
reader; anything but a result or InputError is a crash (libFuzzer stops and prints the input).

Run by tests/fuzz/test_atheris.py for a fixed number of iterations from the seed corpus it
writes (valid files of each format); by hand: ``python tests/fuzz/atheris_readers.py CORPUS
-runs=100000``.
"""

from __future__ import annotations

import os
import sys
import tempfile

import atheris

with atheris.instrument_imports(include=["flowverify"]):
    from flowverify.certify.thresholds_file import load_thresholds
    from flowverify.errors import InputError
    from flowverify.formats import (
        Detections,
        load_detections,
        load_ground_truth,
        load_scores,
        load_templates,
    )
    from flowverify.formats.coco import load_image_index
    from flowverify.io import read_image
    from flowverify.verify.config import VerifyConfig

SCRATCH = os.environ.get("FLOWVERIFY_ATHERIS_SCRATCH") or tempfile.mkdtemp(prefix="fv-atheris-")
DETS = Detections.from_records(
    [
        {"id": i, "image_id": 1, "category_id": 1, "bbox": [0, 0, 5, 5], "score": 0.5}
        for i in range(3)
    ]
)
JSON_READERS = (
    load_ground_truth,
    load_detections,
    load_templates,
    lambda p: load_scores(p, DETS),
    lambda p: load_image_index(p, SCRATCH),
    VerifyConfig.named,
    load_thresholds,
)


def one_input(data: bytes) -> None:
    path = os.path.join(SCRATCH, "case.png" if data[:4] == b"\x89PNG" else "case.json")
    with open(path, "wb") as fh:
        fh.write(data)
    readers = (read_image,) if path.endswith(".png") else JSON_READERS
    for read in readers:
        try:
            read(path)
        except InputError:
            pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
