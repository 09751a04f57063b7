"""Per-viewpoint score files: ``[{"id": detection_id, "scores": [V floats]}, ...]``.

One float per template viewpoint, in the order of the object's template list. A test that has a
single value per detection (SimObj) repeats it V times, or writes V = 1, which broadcasts against
any V when files are combined.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowverify.errors import InputError, entry_label
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.coco import Detections, _is_real
from flowverify.formats.schema import id_value
from flowverify.formats.templates import MAX_VIEWPOINTS


@dataclass(frozen=True)
class ScoreTable:
    """Scores of one test aligned with a Detections object: ``values [N x V] float64``."""

    name: str
    path: str
    values: np.ndarray

    @property
    def num_viewpoints(self) -> int:
        return int(self.values.shape[1])


def load_scores(path: str | os.PathLike, dets: Detections, name: str | None = None) -> ScoreTable:
    """Read a score file and align it with ``dets``; every detection must have exactly one entry."""
    path = str(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError("a score file must be a JSON list of {id, scores}", path)
    rows: dict[int, list[float]] = {}
    width = None
    for i, rec in enumerate(data):
        entry = entry_label(i, rec)
        if not isinstance(rec, dict) or "id" not in rec or "scores" not in rec:
            raise InputError("each entry needs 'id' and 'scores'", path, entry)
        id_value(rec["id"], "'id'", path, entry)
        index = dets.index.get(rec["id"])
        if index is None:
            raise InputError(
                f"unknown detection id {rec['id']!r} (not in {dets.path})", path, entry
            )
        if index in rows:
            raise InputError(f"duplicate entry for detection id {rec['id']!r}", path, entry)
        scores = rec["scores"]
        if not isinstance(scores, list) or not scores or not all(_is_real(v) for v in scores):
            raise InputError("'scores' must be a non-empty list of numbers", path, entry)
        if len(scores) > MAX_VIEWPOINTS:
            raise InputError(
                f"{len(scores)} scores: more viewpoints than the limit of {MAX_VIEWPOINTS}",
                path,
                entry,
            )
        if width is None:
            width = len(scores)
        elif len(scores) != width:
            raise InputError(
                f"inconsistent V: {len(scores)} scores where earlier entries have {width}",
                path,
                entry,
            )
        if not all(math.isfinite(v) for v in scores):
            raise InputError(f"'scores' has a NaN or infinite value: {scores!r}", path, entry)
        rows[index] = scores
    if len(rows) != len(dets):
        missing = [dets.ids[i] for i in range(len(dets)) if i not in rows]
        shown = ", ".join(repr(m) for m in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise InputError(
            f"misses {len(missing)} of {len(dets)} detections of {dets.path} (ids {shown})", path
        )
    values = np.zeros((len(dets), width or 1), dtype=np.float64)
    for index, scores in rows.items():
        values[index] = scores
    return ScoreTable(name or Path(path).stem, path, values)


def write_scores(path: str | os.PathLike, dets: Detections, values: np.ndarray) -> Path:
    """Write ``values [N x V]`` (aligned with ``dets``) as a score file, atomically."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] != len(dets):
        raise ValueError(f"values must be [N x V] with N={len(dets)}, got shape {values.shape}")
    records = [
        {"id": det_id, "scores": row.tolist()} for det_id, row in zip(dets.ids, values, strict=True)
    ]
    return write_json_atomic(path, records)
