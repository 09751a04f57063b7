"""Readers and writers for the files that flow between pipeline stages.

All readers validate on load and raise :class:`flowverify.errors.InputError`; all writers are
atomic (a temporary file in the same folder, then ``os.replace``).
"""

from flowverify.formats.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from flowverify.formats.coco import (
    Detections,
    GroundTruth,
    load_detections,
    load_ground_truth,
)
from flowverify.formats.scores import ScoreTable, load_scores, write_scores
from flowverify.formats.templates import TemplateObject, load_templates

__all__ = [
    "Detections",
    "GroundTruth",
    "ScoreTable",
    "TemplateObject",
    "load_detections",
    "load_ground_truth",
    "load_scores",
    "load_templates",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_scores",
    "write_text_atomic",
]
