"""COCO ground truth and detector results.

Records
-------
GroundTruth
    ``image_ids``: list, in file order (ints or strings, as in the file).
    ``ann_*``: one entry per annotation. ``ann_boxes_xywh`` is ``[M x 4] float64`` in image pixels
    (COCO ``[x, y, w, h]``, continuous coordinates); ``ann_area`` is the file's ``area`` (``w*h``
    where absent); ``ann_iscrowd`` is ``[M] bool``.
    ``category_names``: declared categories (``{id: name}``); ``category_ids`` adds the ids that
    annotations use without declaring them (the published W-RGBD file does this).
Detections
    A detector's results: ``records`` keeps every input dict unchanged (extra fields preserved);
    ``ids``, ``image_ids`` are lists, ``category_ids [N] int64``, ``boxes_xywh [N x 4] float64``,
    ``scores [N] float64``. When no record has an ``id``, ids ``0..N-1`` in file order are assigned
    (``ids_assigned``); a file where only some records have one is refused.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowverify.errors import InputError, entry_label
from flowverify.formats.atomic import read_json
from flowverify.formats.schema import (
    IdKind,
    int_value,
    is_int,
    is_real,
    real_value,
    str_value,
)
from flowverify.geometry import xywh_to_xyxy

_is_int, _is_real = is_int, is_real  # the names the other readers import


MAX_COORD = 1e6  # pixels: no corner of a real image's box lies further from its origin


def check_box_xywh(bbox: Any, path: str, entry: str) -> list[float]:
    """Return ``bbox`` as four floats, or raise: it must be four finite numbers with w, h > 0
    and both corners within :data:`MAX_COORD` of the origin.

    The image's stated ``width`` / ``height`` are no limit: detectors' boxes and published ground
    truth reach past them (the W-RGBD file's 960 x 540 images have boxes out to x = 5,761), but
    ``[0, 0, 1e200, 1e200]`` is finite and its area is not, and no image has a pixel 1e6 away."""
    if not isinstance(bbox, list | tuple) or len(bbox) != 4 or not all(_is_real(v) for v in bbox):
        raise InputError(f"'bbox' must be [x, y, w, h] (4 numbers), got {bbox!r}", path, entry)
    box = [float(v) for v in bbox]
    if not all(math.isfinite(v) for v in box):
        raise InputError(f"'bbox' has a non-finite value: {bbox!r}", path, entry)
    if box[2] <= 0 or box[3] <= 0:
        raise InputError(
            f"'bbox' width and height must be > 0, got w={box[2]:g} h={box[3]:g}", path, entry
        )
    corners = (box[0], box[1], box[0] + box[2], box[1] + box[3])
    if not all(abs(v) <= MAX_COORD for v in corners):
        raise InputError(
            f"'bbox' {bbox!r:.80} reaches beyond {MAX_COORD:g} px: no image is that large",
            path,
            entry,
        )
    return box


def _require(record: Any, keys: tuple[str, ...], path: str, entry: str) -> None:
    if not isinstance(record, dict):
        raise InputError(f"expected an object, got {type(record).__name__}", path, entry)
    missing = [k for k in keys if k not in record]
    if missing:
        raise InputError(f"missing field(s) {', '.join(repr(k) for k in missing)}", path, entry)


def _iscrowd(value: Any, path: str, entry: str) -> bool:
    """COCO's ``iscrowd``: 0 or 1 (or a JSON boolean); ``"yes"`` is refused, not read as true."""
    if isinstance(value, bool) or (is_int(value) and value in (0, 1)):
        return bool(value)
    raise InputError(f"'iscrowd' must be 0 or 1, got {value!r:.60}", path, entry)


def _check_image_fields(img: dict, path: str, entry: str) -> None:
    """The optional fields of an images entry that commands use: ``file_name`` (a non-empty
    relative path) and ``width`` / ``height`` (pixels, 1 .. MAX_SIDE)."""
    if "file_name" in img:
        name = str_value(img["file_name"], "'file_name'", path, entry)
        if "\x00" in name:
            raise InputError("'file_name' contains a NUL character", path, entry)
    for key in ("width", "height"):
        if key in img:
            int_value(img[key], f"'{key}'", path, entry, lo=1, hi=MAX_SIDE)


MAX_SIDE = 65535  # pixels; what PNG and JPEG decoders here accept per side


@dataclass
class GroundTruth:
    """COCO ground truth, validated (see the module docstring for the fields)."""

    path: str
    dataset: dict
    image_ids: list
    category_names: dict[int, str]
    category_ids: set[int]
    ann_ids: np.ndarray
    ann_image_ids: list
    ann_category_ids: np.ndarray
    ann_boxes_xywh: np.ndarray
    ann_area: np.ndarray
    ann_iscrowd: np.ndarray
    image_index: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.image_index = {img: i for i, img in enumerate(self.image_ids)}


def load_ground_truth(path: str | os.PathLike) -> GroundTruth:
    """Read and validate a COCO ground-truth file (images, annotations, optional categories)."""
    path = str(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError("a COCO ground-truth file must be a JSON object", path)
    for key in ("images", "annotations"):
        if not isinstance(data.get(key), list):
            raise InputError(f"missing list '{key}'", path)
    image_ids = _gt_image_ids(data["images"], path)
    names = _gt_category_names(data, path)
    ann_ids, ann_cats, boxes, areas, crowd, ann_images = _gt_annotations(
        data["annotations"], set(image_ids), path
    )
    return GroundTruth(
        path=path,
        dataset=data,
        image_ids=image_ids,
        category_names=names,
        category_ids=set(names) | {int(c) for c in ann_cats},
        ann_ids=ann_ids,
        ann_image_ids=ann_images,
        ann_category_ids=ann_cats,
        ann_boxes_xywh=boxes,
        ann_area=areas,
        ann_iscrowd=crowd,
    )


def _gt_image_ids(images: list, path: str) -> list:
    """The ground truth's image ids, in file order (each entry checked)."""
    image_ids: list = []
    seen: set = set()
    image_kind = IdKind("image 'id'", path)
    for i, img in enumerate(images):
        entry = f"images {entry_label(i, img)}"
        _require(img, ("id",), path, entry)
        image_kind.check(img["id"], entry)
        if img["id"] in seen:
            raise InputError(f"duplicate image id {img['id']!r}", path, entry)
        _check_image_fields(img, path, entry)
        seen.add(img["id"])
        image_ids.append(img["id"])
    return image_ids


def _gt_category_names(data: dict, path: str) -> dict[int, str]:
    """``{category id: name}`` of the optional ``categories`` list."""
    names: dict[int, str] = {}
    categories = data.get("categories", []) or []
    if not isinstance(categories, list):
        raise InputError("'categories' must be a list", path)
    for i, cat in enumerate(categories):
        entry = f"categories {entry_label(i, cat)}"
        _require(cat, ("id",), path, entry)
        cid = int_value(cat["id"], "category 'id'", path, entry)
        if cid in names:
            raise InputError(f"duplicate category id {cid}", path, entry)
        names[cid] = str(cat.get("name", cid))
    return names


def _gt_annotations(anns: list, image_ids: set, path: str) -> tuple:
    """``(ids, category ids, boxes xywh, areas, iscrowd, image ids)`` of the annotations, each
    checked (``image_ids``: the images the file lists)."""
    m = len(anns)
    ann_ids = np.zeros(m, dtype=np.int64)
    ann_cats = np.zeros(m, dtype=np.int64)
    boxes = np.zeros((m, 4), dtype=np.float64)
    areas = np.zeros(m, dtype=np.float64)
    crowd = np.zeros(m, dtype=bool)
    ann_images: list = []
    seen_ann: set = set()
    for i, ann in enumerate(anns):
        entry = f"annotations {entry_label(i, ann)}"
        _check_annotation_ids(ann, seen_ann, image_ids, path, entry)
        seen_ann.add(ann["id"])
        boxes[i] = check_box_xywh(ann["bbox"], path, entry)
        area = ann.get("area", boxes[i, 2] * boxes[i, 3])
        if not _is_real(area) or not math.isfinite(area) or area < 0:
            raise InputError(f"'area' must be a finite number >= 0, got {area!r:.60}", path, entry)
        areas[i] = area
        crowd[i] = _iscrowd(ann.get("iscrowd", 0), path, entry)
        ann_ids[i] = ann["id"]
        ann_cats[i] = ann["category_id"]
        ann_images.append(ann["image_id"])
    return ann_ids, ann_cats, boxes, areas, crowd, ann_images


def _check_annotation_ids(ann, seen_ann: set, image_ids: set, path: str, entry: str) -> None:
    """An annotation's required fields, its unique ``id``, known ``image_id`` and int
    ``category_id``."""
    _require(ann, ("id", "image_id", "category_id", "bbox"), path, entry)
    if not _is_int(ann["id"]) or ann["id"] in seen_ann:
        raise InputError(
            f"annotation 'id' must be a unique int, got {ann['id']!r:.60}", path, entry
        )
    int_value(ann["id"], "annotation 'id'", path, entry)
    if (
        not isinstance(ann["image_id"], int | str)
        or isinstance(ann["image_id"], bool)
        or ann["image_id"] not in image_ids
    ):
        raise InputError(f"unknown image_id {ann['image_id']!r:.60}", path, entry)
    int_value(ann["category_id"], "'category_id'", path, entry)


@dataclass
class Detections:
    """Detections of one or many images, the one detection type of every stage (see the module
    docstring for the fields); modelled on ``supervision.Detections``."""

    path: str
    records: list[dict]
    ids: list
    image_ids: list
    category_ids: np.ndarray
    boxes_xywh: np.ndarray
    scores: np.ndarray
    ids_assigned: bool = False
    index: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.index = {det_id: i for i, det_id in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def xyxy(self) -> np.ndarray:
        """Boxes ``[N x 4] float64`` as corners ``x0, y0, x1, y1`` (image pixels)."""
        return xywh_to_xyxy(self.boxes_xywh)

    def select(self, index) -> Detections:
        """The detections at ``index`` (positions or a boolean mask), in that order; records
        and ids are kept."""
        idx = np.arange(len(self))[np.asarray(index, dtype=None if len(index) else int)]
        return Detections(
            self.path,
            [self.records[i] for i in idx],
            [self.ids[i] for i in idx],
            [self.image_ids[i] for i in idx],
            self.category_ids[idx],
            self.boxes_xywh[idx],
            self.scores[idx],
            self.ids_assigned,
        )

    def by_image(self) -> dict:
        """``{image_id: [positions]}`` in order of first appearance."""
        groups: dict = {}
        for i, img in enumerate(self.image_ids):
            groups.setdefault(img, []).append(i)
        return groups

    def for_image(self, image_id) -> Detections:
        """The detections of one image."""
        return self.select([i for i, img in enumerate(self.image_ids) if img == image_id])

    @classmethod
    def from_records(
        cls, records: list, path: str = "<detections>", gt: GroundTruth | None = None
    ) -> Detections:
        """Validate a list of COCO result dicts; with ``gt``, images and categories must be
        known to it."""
        if not isinstance(records, list):
            raise InputError("a detections file must be a JSON list of results", path)
        n = len(records)
        with_id = sum(1 for r in records if isinstance(r, dict) and "id" in r)
        if 0 < with_id < n:
            raise InputError(
                f"{with_id} of {n} detections have an 'id': give every detection one or none", path
            )
        ids_assigned = with_id == 0
        ids: list = []
        image_ids: list = []
        cats = np.zeros(n, dtype=np.int64)
        boxes = np.zeros((n, 4), dtype=np.float64)
        scores = np.zeros(n, dtype=np.float64)
        seen: set = set()
        id_kind, image_kind = IdKind("'id'", path), IdKind("'image_id'", path)
        for i, rec in enumerate(records):
            entry = entry_label(i, rec)
            _require(rec, ("image_id", "category_id", "bbox", "score"), path, entry)
            det_id = i if ids_assigned else id_kind.check(rec["id"], entry)
            if det_id in seen:
                raise InputError(f"duplicate detection id {det_id!r}", path, entry)
            seen.add(det_id)
            image_kind.check(rec["image_id"], entry)
            int_value(rec["category_id"], "'category_id'", path, entry)
            score = real_value(rec["score"], "'score'", path, entry)
            boxes[i] = check_box_xywh(rec["bbox"], path, entry)
            if gt is not None:
                if rec["image_id"] not in gt.image_index:
                    raise InputError(
                        f"image_id {rec['image_id']!r} is not in the ground truth {gt.path}",
                        path,
                        entry,
                    )
                if int(rec["category_id"]) not in gt.category_ids:
                    raise InputError(
                        f"category_id {rec['category_id']} is unknown to the ground truth {gt.path}",
                        path,
                        entry,
                    )
            ids.append(det_id)
            image_ids.append(rec["image_id"])
            cats[i] = rec["category_id"]
            scores[i] = score
        return cls(path, records, ids, image_ids, cats, boxes, scores, ids_assigned)

    def to_records(self, **columns: np.ndarray | list) -> list[dict]:
        """Copies of the input records with ``id`` filled in and ``columns`` set per detection.

        The input records are never modified; each keyword gives one value per detection (numpy
        scalars become plain Python numbers so the result serialises as JSON).
        """
        out = []
        for i, rec in enumerate(self.records):
            new = copy.deepcopy(rec)
            new["id"] = self.ids[i]
            for name, values in columns.items():
                value = values[i]
                new[name] = value.item() if isinstance(value, np.generic) else value
            out.append(new)
        return out


def load_detections(path: str | os.PathLike, gt: GroundTruth | None = None) -> Detections:
    """Read and validate a COCO results file (``[{id, image_id, category_id, bbox, score}, ...]``)."""
    path = str(path)
    return Detections.from_records(read_json(path), path, gt)


@dataclass(frozen=True)
class ImageEntry:
    """One entry of a COCO file's ``images``: the file (``root / file_name``) and, when the file
    gives them, its ``width`` and ``height`` in pixels (None otherwise)."""

    path: str
    width: int | None = None
    height: int | None = None


def read_images_file(path: str | os.PathLike) -> dict:
    """A COCO file with a list ``images`` (its entries are checked by :func:`index_images`)."""
    path = str(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError("a COCO file must be a JSON object with a list 'images'", path)
    if not isinstance(data.get("images"), list):
        raise InputError("missing list 'images'", path)
    return data


def load_image_index(path: str | os.PathLike, root: str | os.PathLike) -> dict:
    """``{image_id: ImageEntry}`` from a COCO file's ``images`` (see :func:`index_images`)."""
    return index_images(read_images_file(path)["images"], root, str(path))


def index_images(images: list, root: str | os.PathLike, path: str) -> dict:
    """``{image_id: ImageEntry}`` from COCO ``images`` entries (``id``, ``file_name``, optional
    ``width`` / ``height``), validated: every entry has an id (one type per list, no duplicates)
    and a non-empty ``file_name``; ``path`` names the list in messages."""
    out: dict = {}
    kind = IdKind("image 'id'", path)
    for i, img in enumerate(images):
        entry = f"images {entry_label(i, img)}"
        _require(img, ("id", "file_name"), path, entry)
        image_id = kind.check(img["id"], entry)
        if image_id in out:
            raise InputError(f"duplicate image id {image_id!r}", path, entry)
        _check_image_fields(img, path, entry)
        out[image_id] = ImageEntry(
            str(Path(root) / img["file_name"]), img.get("width"), img.get("height")
        )
    return out
