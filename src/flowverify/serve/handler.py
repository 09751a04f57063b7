"""The library behind the service: one Detector, one Verifier, the objects; one thread uses them.

Every method that touches models or the enrolled objects runs on the worker's single inference
thread (:mod:`flowverify.serve.app` queues requests onto it), so none of them locks. Objects come
from the ``--objects`` list (read-only) and from the store (:mod:`flowverify.serve.store`);
:meth:`RequestHandler.sync` picks up enrolments and deletions made by any worker, by comparing the
store index's stamp before each request.

Result records (``/v1/detect`` and ``/v1/verify``), COCO conventions, boxes ``[x, y, w, h]`` in
image pixels::

    {"id": 0, "category_id": 3, "category_name": "mug", "bbox": [x, y, w, h],
     "score": the verification score (the library's verification_scores: the probability
              that the detection is right with a combiner, else the re-ranked score in (0, 1],
              passing above failing), or the detector score when not verified,
     "detector_score": float, "passed": bool | None (None: not verified),
     "best_viewpoint": int | None (index into the object's templates), "viewpoints": [int],
     "scores": {test: [one float per used viewpoint]}, "failed_tests": [str],
     "probability": float | None (the verification probability; None: the pass rule)}
"""

from __future__ import annotations

import math
import time
import unicodedata
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.formats.templates import load_templates
from flowverify.serve.errors import ApiError
from flowverify.serve.images import decode_image, decode_rgba
from flowverify.serve.settings import ServeSettings
from flowverify.serve.store import ObjectStore
from flowverify.verify.batch import verification_scores
from flowverify.verify.enroll import extract_mask
from flowverify.verify.objects import EnrolledObject, load_objects, viewpoint_subset
from flowverify.verify.verdict import Verdict
from flowverify.verify.verifier import Verifier

MAX_TEMPLATE_SIDE = 1024  # enrolment photos are scaled down to this longer side first
MIN_PHOTO_SIDE = 32  # as the detector's smallest image
MAX_NAME = 100
SUBSET_VERIFIERS = 4  # distinct ``viewpoints`` values kept encoded


def check_name(name: str) -> str:
    """A display name: 1..100 printable characters; it only ever goes into JSON, never a path."""
    name = name.strip()
    if not 1 <= len(name) <= MAX_NAME:
        raise ApiError(422, "invalid_name", f"name must have 1 to {MAX_NAME} characters")
    if any(unicodedata.category(c).startswith("C") for c in name):
        raise ApiError(422, "invalid_name", "name has control or unassigned characters")
    return name


def _finite(values) -> list:
    return [float(v) if math.isfinite(v) else None for v in values]


class RequestHandler:
    """Models and objects of one worker; construct cheaply, then :meth:`load` (seconds)."""

    def __init__(self, settings: ServeSettings):
        self.settings = settings
        self.config = settings.verify()
        self.base: dict[int, EnrolledObject] = load_objects(
            load_templates(settings.objects), Path(settings.objects).parent
        )
        self.store = ObjectStore(settings.store) if settings.store else None
        self.objects: dict[int, EnrolledObject] = dict(self.base)
        self.stored: dict[int, dict] = {}
        self._stamp: tuple | None = None
        self._subsets: OrderedDict[int, Verifier] = OrderedDict()
        self.detector = None
        self.verifier: Verifier | None = None

    # -- loading and the store ------------------------------------------------------------
    def load(self) -> None:
        """Load the detector and verifier weights and encode every object's templates once."""
        # lazy: the detector loads torch, only a worker's start needs it
        import torch

        from flowverify.detect.api import Detector

        if self.settings.threads:
            torch.set_num_threads(self.settings.threads)
        self.detector = Detector.from_pretrained(
            self.settings.weights, top_k=self.settings.max_top_k, runtime=self.settings.runtime
        )
        # its weights: config.weights, else the matcher's default
        self.verifier = Verifier(
            self.objects, self.settings.matcher, self.config, runtime=self.settings.runtime
        )
        if self.base:
            self.detector.enroll(self.base)
            self.verifier.prepare(list(self.base))
        self.sync()

    def sync(self) -> None:
        """Enrol objects the store gained and forget those it lost since the last call."""
        if self.store is None or self.store.stamp() == self._stamp:
            return
        stamp = self.store.stamp()
        entries = {e["category_id"]: e for e in self.store.entries()}
        clash = sorted(set(entries) & set(self.base))
        if clash:
            raise InputError(f"store objects {clash} have the ids of --objects entries")
        for cid in set(self.stored) - set(entries):
            del self.objects[cid]  # the Verifier holds this dict; the Detector is asked by id
        for cid in sorted(set(entries) - set(self.stored)):
            obj = self.store.load(entries[cid])
            self.objects[cid] = obj
            self.detector.enroll({cid: obj})
            self.verifier.prepare([cid])
        self.stored, self._stamp = entries, stamp
        self._subsets.clear()

    # -- requests ---------------------------------------------------------------------------
    def detect(
        self,
        data: bytes,
        object_ids: list[int] | None,
        top_k: int,
        verify: bool,
        viewpoints: int | None,
        min_probability: float | None = None,
    ) -> tuple[list[dict], dict]:
        """Result records for an uploaded image and timings per stage (ms)."""
        t0 = time.perf_counter()
        image = decode_image(data, self.settings.max_pixels)
        self.sync()
        ids = self._check_ids(object_ids)
        t1 = time.perf_counter()
        dets = self.detector.detect(image, ids)
        dets = dets.select(np.arange(min(top_k, len(dets))))
        t2 = time.perf_counter()
        verifier = self._verifier(viewpoints, min_probability) if verify else None
        verdicts = verifier.verify(image, dets) if verifier is not None else None
        t3 = time.perf_counter()
        ms = {"decode_ms": (t1 - t0) * 1e3, "detect_ms": (t2 - t1) * 1e3}
        ms["verify_ms"] = (t3 - t2) * 1e3
        return self._results(dets, verdicts, viewpoints), ms

    def verify(
        self,
        data: bytes,
        detections: list,
        viewpoints: int | None,
        min_probability: float | None = None,
    ) -> tuple[list[dict], dict]:
        """Verdicts on the caller's boxes (COCO results without ``image_id``) in an image."""
        t0 = time.perf_counter()
        image = decode_image(data, self.settings.max_pixels)
        self.sync()
        dets = self._check_boxes(detections, image.shape[:2])
        t1 = time.perf_counter()
        verdicts = self._verifier(viewpoints, min_probability).verify(image, dets)
        t2 = time.perf_counter()
        ms = {"decode_ms": (t1 - t0) * 1e3, "verify_ms": (t2 - t1) * 1e3}
        return self._results(dets, verdicts, viewpoints), ms

    def enroll(
        self,
        name: str,
        photos: list[bytes],
        masks: list[bytes] | None,
        category_id: int | None = None,
        negative: bool = False,
    ) -> dict:
        """Add an object from photos (masks: given, else alpha, else extracted as ``enroll``);
        ``negative``: a distractor (a rival of the others, never detected)."""
        if self.store is None:
            raise ApiError(409, "read_only", "enrolment needs a store: start with --store DIR")
        name = check_name(name)
        if any(o.name == name for o in self.base.values()):
            raise ApiError(409, "name_taken", f"{name!r} is an object of --objects")
        if not 1 <= len(photos) <= self.settings.max_photos:
            raise ApiError(
                422,
                "photo_count",
                f"give 1 to {self.settings.max_photos} photos, got {len(photos)}",
            )
        if masks and len(masks) != len(photos):
            raise ApiError(422, "mask_count", f"{len(masks)} masks for {len(photos)} photos")
        images, bools, sources = [], [], []
        for i, data in enumerate(photos):
            rgb, mask, how = self._photo(i, data, masks[i] if masks else None)
            images.append(rgb)
            bools.append(mask)
            sources.append(how)
        try:
            entry = self.store.add(
                name, images, bools, sources, set(self.base), category_id, negative
            )
        except InputError as exc:
            raise ApiError(409, "conflict", str(exc)) from None
        self.sync()
        return entry

    def delete(self, category_id: int) -> None:
        if category_id in self.base:
            raise ApiError(409, "read_only", f"object {category_id} comes from --objects")
        if self.store is None or not self.store.remove(category_id):
            raise ApiError(404, "unknown_object", f"no object with id {category_id}")
        self.sync()

    # -- reading (safe from any thread: --objects is fixed at start, the store is on disk) ----
    def catalog(self) -> list[dict]:
        """Every object: ``{"id", "name", "views", "source": "objects"|"store", "mask_sources"}``."""
        rows = [
            {
                "id": c,
                "name": o.name,
                "views": len(o.images),
                "source": "objects",
                "mask_sources": None,
                "negative": o.negative,
            }
            for c, o in self.base.items()
        ]
        for e in self.store.entries() if self.store else []:
            rows.append(
                {
                    "id": e["category_id"],
                    "name": e["category_name"],
                    "views": len(e["image_files"]),
                    "source": "store",
                    "mask_sources": e.get("mask_sources"),
                    "negative": e.get("negative", False),
                }
            )
        return sorted(rows, key=lambda r: r["id"])

    def template(self, category_id: int, view: int) -> np.ndarray:
        """One template as RGBA ``uint8``, the mask in the alpha channel (what enrolment reads)."""
        if category_id in self.base:
            obj, i = self.base[category_id], view
        else:
            entry = next(
                (
                    e
                    for e in (self.store.entries() if self.store else [])
                    if e["category_id"] == category_id
                ),
                None,
            )
            if entry is None:
                raise ApiError(404, "unknown_object", f"no object with id {category_id}")
            obj, i = (
                (self.store.load(entry, view), 0) if view < len(entry["image_files"]) else (None, 0)
            )
        if obj is None or not 0 <= i < len(obj.images):
            raise ApiError(404, "unknown_view", f"object {category_id} has no template {view}")
        return np.dstack([obj.images[i], obj.masks[i].astype(np.uint8) * 255])

    # -- helpers ----------------------------------------------------------------------------
    def _photo(self, i: int, data: bytes, mask_data: bytes | None):
        what = f"photo {i}"
        img = decode_rgba(data, self.settings.max_pixels, what)
        if min(img.shape[:2]) < MIN_PHOTO_SIDE:  # GrabCut fails on tinier photos
            raise ApiError(
                422,
                "photo_too_small",
                f"{what} is {img.shape[1]} x {img.shape[0]} px; "
                f"at least {MIN_PHOTO_SIDE} px on each side needed",
            )
        given = None
        if mask_data is not None:
            given = decode_rgba(mask_data, self.settings.max_pixels, f"mask {i}")[..., :3].max(2)
            if given.shape != img.shape[:2]:
                raise ApiError(
                    422, "mask_size", f"mask {i} is {given.shape[::-1]}, photo {img.shape[1::-1]}"
                )
        scale = MAX_TEMPLATE_SIDE / max(img.shape[:2])
        if scale < 1:
            size = (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            if given is not None:
                given = cv2.resize(given, size, interpolation=cv2.INTER_NEAREST)
        rgb = np.ascontiguousarray(img[..., :3])
        # the order of flowverify enroll: a given mask, else the alpha channel, else extraction
        if given is not None:
            mask, how = given > 127, "mask file"
        elif img.shape[2] == 4 and img[..., 3].min() < 255:
            mask, how = img[..., 3] > 127, "alpha"
        else:
            mask, how = extract_mask(rgb)
        if not mask.any():
            raise ApiError(422, "empty_mask", f"{what}: no object found ({how})")
        return rgb, mask, how

    def _check_ids(self, object_ids: list[int] | None) -> list[int]:
        positive = sorted(c for c, o in self.objects.items() if not o.negative)
        ids = positive if object_ids is None else list(dict.fromkeys(object_ids))
        if not positive:
            raise ApiError(409, "no_objects", "no objects enrolled: POST /v1/objects first")
        unknown = [i for i in ids if i not in self.objects]
        if unknown:
            raise ApiError(422, "unknown_object", f"object ids not enrolled: {unknown[:10]}")
        negative = [i for i in ids if self.objects[i].negative]
        if negative:
            raise ApiError(
                422,
                "negative_object",
                f"objects {negative[:10]} are negatives (distractors): they are not detected",
            )
        if not ids:
            raise ApiError(422, "no_objects", "object_ids is empty")
        return ids

    def _check_boxes(self, detections: list, shape: tuple[int, int]) -> Detections:
        if not isinstance(detections, list):
            raise ApiError(422, "invalid_detections", "detections must be a JSON list")
        if len(detections) > self.settings.max_boxes:
            raise ApiError(
                413,
                "too_many_boxes",
                f"{len(detections)} boxes; the limit is {self.settings.max_boxes}",
            )
        records = [dict(d, image_id=0) if isinstance(d, dict) else d for d in detections]
        try:
            dets = Detections.from_records(records, "detections")
        except InputError as exc:
            raise ApiError(422, "invalid_detections", str(exc)) from None
        except OverflowError:  # an id beyond int64, which the records' arrays hold
            raise ApiError(422, "invalid_detections", "a category_id is out of range") from None
        h, w = shape
        for i, (cat, (x, y, bw, bh)) in enumerate(
            zip(dets.category_ids, dets.boxes_xywh, strict=True)
        ):
            if int(cat) not in self.objects:
                raise ApiError(
                    422, "unknown_object", f"detection {i}: object {int(cat)} not enrolled"
                )
            if x >= w or y >= h or x + bw <= 0 or y + bh <= 0:
                raise ApiError(
                    422, "box_outside", f"detection {i}: box lies outside the {w} x {h} image"
                )
            if bw > 2 * w or bh > 2 * h:
                raise ApiError(
                    422, "box_too_large", f"detection {i}: box is over twice the image's size"
                )
        return dets

    def _verifier(self, viewpoints: int | None, min_probability: float | None = None) -> Verifier:
        """The verifier over all viewpoints, or over ``viewpoints`` equally spaced ones (cached),
        at the operating point ``min_probability`` when given (a request's)."""
        if not viewpoints:
            verifier = self.verifier
        else:
            if viewpoints not in self._subsets:  # the matcher and prepared templates are shared
                self._subsets[viewpoints] = self.verifier.subset(viewpoints)
                while len(self._subsets) > SUBSET_VERIFIERS:
                    self._subsets.popitem(last=False)
            self._subsets.move_to_end(viewpoints)
            verifier = self._subsets[viewpoints]
        if min_probability is None:
            return verifier
        if not verifier.decision.gives_probability:
            raise ApiError(
                422,
                "no_probability",
                "min_probability needs a verification probability; this server decides by "
                f"{verifier.config.decision!r}, which gives none (see its --config)",
            )
        return verifier.variant(verifier.config.at_operating_point(min_probability))

    def _results(
        self, dets: Detections, verdicts: list[Verdict] | None, viewpoints: int | None
    ) -> list[dict]:
        scores = dets.scores
        if verdicts is not None:
            ranked = verification_scores(dets, verdicts)
        out = []
        for i in range(len(dets)):
            cat = int(dets.category_ids[i])
            obj = self.objects[cat]
            idx = viewpoint_subset(len(obj.images), viewpoints)
            rec = {
                "id": i,
                "category_id": cat,
                "category_name": obj.name,
                "bbox": dets.boxes_xywh[i].tolist(),
                "score": float(scores[i]),
                "detector_score": float(scores[i]),
                "passed": None,
                "best_viewpoint": None,
                "viewpoints": idx,
                "scores": {},
                "failed_tests": [],
                "probability": None,
                "duplicate": None,
            }
            if verdicts is not None:
                v = verdicts[i]
                rec["score"] = float(ranked[i])
                rec["passed"] = bool(v.passed)
                rec["best_viewpoint"] = idx[v.best_viewpoint] if v.best_viewpoint >= 0 else None
                rec["scores"] = {t: _finite(s) for t, s in v.scores.items()}
                rec["failed_tests"] = list(v.reasons)
                rec["probability"] = v.probability
                rec["duplicate"] = bool(v.duplicate)
            out.append(rec)
        out.sort(key=lambda rec: (-rec["score"], rec["id"]))
        return out
