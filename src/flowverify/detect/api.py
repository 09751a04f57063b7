"""The public face of the one-shot detector.

``det = Detector.from_pretrained()`` loads the shipped head weights (the encoder is the
ImageNet EfficientNet-Lite0 from its PyPI package; no network); ``det.enroll(objects)`` caches
each object's template features once; ``det.detect(image_rgb)`` returns :class:`flowverify.formats.coco.Detections` of every
enrolled object, after
per-object NMS at IoU 0.5, the box refiner where the weights carry one
(:mod:`flowverify.detect.refine`; NMS again over the refitted boxes), the box re-scoring and a
top-k per image. Images of any size are resized so that their
longer side is 960 px (the training scenes' size) and the boxes mapped back.

Three settings, at enrolment and detection time (no retraining):

* ``scales`` (default :data:`flowverify.detect.SCENE_SCALES`, one pass at 1.25): the scene is
  searched at these fractions of its 960-px size. The largest pass keeps every box; a smaller
  pass is for what the largest cannot match, the boxes at least the largest template (192 px)
  long in the largest pass's frame (:func:`pass_floors`); one object's boxes are merged over the
  passes by NMS. A larger scene sees a small object at more stride-16 cells: 1.25 against 1.0
  found 9.4 points more of LM-O val's instances among a photo's best 100; ``(2.0, 1.0)`` (the
  full-size pass keeps the large objects) more again, at about 3.3 times one pass at 1.2 (the
  model card's recall study);
* ``rotations`` (off): every template is also enrolled turned by these angles (multiples of 90
  degrees, exact pixel rotations), so that an object on its side or upside down matches a view;
  on the shifted eth80 val split it lowered mAP (``benchmarks/studies/shift_detect.py``);
* ``precision`` ("auto"): the template-to-scene similarity products in bfloat16 where the CPU
  multiplies it natively (each similarity within 2 x 2**-8; val mAP within 0.001 of float32's,
  recall within 0.003, at 0.79 times its time: the model card), and the heads' and the
  refiner's layers with them (:func:`flowverify.detect.model.reduced`); "float32" for the exact
  arithmetic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from flowverify.detect import DEFAULT_WEIGHTS, PER_OBJECT, SCENE_SCALES
from flowverify.detect.features import SCENE_LONG_SIDE, Encoder, resize_scene
from flowverify.detect.model import (
    TEMPLATE_SCALES,
    DetectorConfig,
    DetectorHead,
    QueryFeatures,
    decode,
    similarity_dtype,
)
from flowverify.detect.refine import BoxRefiner, PartMap8, RefineConfig, refit, template_cells8
from flowverify.detect.rescore import (
    RawQuery,
    Rescorer,
    box_features,
    integral_image,
    raw_query,
    similarity_maps,
)
from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.geometry import nms
from flowverify.io import as_rgb, load_checkpoint, resolve_weights
from flowverify.match.onnx_export import export, read_manifest
from flowverify.match.runtime import Graph, cached_export, resolve

WEIGHTS = {
    "detector-s1": "detector_s1.pt",
    "detector-s2": "detector_s2.pt",
    "detector-s3": "detector_s3.pt",  # detector-s2 with the box refiner
    # detector-s3 with the encoder's blocks 8-10 and the heads fine-tuned on shifted and plain
    # training scenes (train-detector --tune-from 8)
    "detector-s4": "detector_s4.pt",
}
# the boxes refitted per scene pass, as a multiple of top_k (the best before refitting): on LM-O
# val the image's best 100 were the same as with every box refitted (the model card)
REFINED_PER_KEPT = 3
MIN_SIDE = 32  # smaller images cannot hold a 40-px object at the training scale


class Detector:
    """TDID-style one-shot detector over enrolled objects (see :mod:`flowverify.detect.model`),
    with the box re-scoring of :mod:`flowverify.detect.rescore` when the weights carry one."""

    def __init__(
        self,
        head: DetectorHead,
        rescorer: Rescorer | None = None,
        refiner: BoxRefiner | None = None,
        nms_iou: float = 0.5,
        top_k: int | None = 100,
        score_floor: float = 0.01,
        per_object: int = PER_OBJECT,
        runtime: str | None = None,
        rotations: tuple[int, ...] = (0,),
        scales: tuple[float, ...] = SCENE_SCALES,
        precision: str = "auto",
        tuned_encoder: dict | None = None,
    ):
        """``runtime``: where the encoder runs, "torch", "onnx" or "openvino" (None:
        :func:`flowverify.match.runtime.resolve`, ONNX Runtime where the ``runtime`` extra is
        installed; the heads run in PyTorch). ``top_k``: detections kept per image (None: no
        cut; ``per_object`` per object still). ``rotations`` (degrees), ``scales`` (fractions of
        the 960-px scene): see the module's docstring. ``precision``: the dtype of the
        template-to-scene similarity products and of the heads' and the refiner's layers
        (:func:`flowverify.detect.model.similarity_dtype`; "auto": bfloat16 where the CPU
        multiplies it natively, "float32" for the exact arithmetic). ``tuned_encoder``: the encoder's
        last blocks fine-tuned (weights that carry an ``encoder``, :func:`flowverify.detect.
        features.load_tuned`)."""
        if not rotations or any(r % 90 for r in rotations):
            raise InputError(f"rotations must be multiples of 90 degrees, got {rotations}")
        if not scales or any(not 0.1 <= s <= 2 for s in scales):
            raise InputError(f"scales must lie in 0.1..2, got {scales}")
        self.rotations = tuple(sorted({int(r) % 360 for r in rotations}))
        self.scales = tuple(float(s) for s in scales)
        self.dtype = similarity_dtype(precision)
        self.head = head.eval()
        self.rescorer = rescorer
        self.refiner = refiner.eval() if refiner is not None else None
        # the heads' and the refiner's layers in the products' dtype too
        for module in (self.head, self.refiner):
            if module is not None:
                module.compute_dtype = self.dtype
        self.encoder = Encoder(tuned=tuned_encoder)
        self.runtime = resolve(runtime, "detector")
        if self.runtime != "torch":
            self.encoder.graph = encoder_graph(self.encoder, self.runtime)
        self.nms_iou, self.top_k = nms_iou, top_k
        self.score_floor, self.per_object = score_floor, per_object
        self._queries: dict[int, QueryFeatures] = {}
        self._raw: dict[int, RawQuery] = {}
        self._cells8: dict[int, torch.Tensor] = {}

    @classmethod
    def from_pretrained(cls, weights: str | Path = DEFAULT_WEIGHTS, **kwargs) -> Detector:
        """Load shipped weights by name (``WEIGHTS``) or a file written by ``export-detector``;
        ``kwargs``: :class:`Detector`'s settings (``runtime`` among them)."""
        state = weights_state(weights)
        head = DetectorHead(DetectorConfig(**state["config"]))
        head.load_state_dict(state["model"])
        rescorer = Rescorer.from_json(state["rescore"]) if state.get("rescore") else None
        refiner = None
        if state.get("refine"):
            refiner = BoxRefiner(RefineConfig(**state["refine"]["config"]))
            refiner.load_state_dict(state["refine"]["model"])
        return cls(head, rescorer, refiner, tuned_encoder=state.get("encoder"), **kwargs)

    @property
    def enrolled(self) -> list[int]:
        return sorted(self._queries)

    @torch.no_grad()
    def enroll(self, objects: dict) -> None:
        """Cache the template features of ``{category_id: EnrolledObject}`` (from
        :func:`flowverify.verify.verifier.load_objects`); objects with one view work too. A
        negative object (a distractor, ``EnrolledObject.negative``) is not searched for."""
        for cat, obj in objects.items():
            if obj.negative:
                continue
            if not obj.images:
                raise InputError(f"object {cat} has no templates")
            images, masks = rotated(obj.images, obj.masks, self.rotations)
            stride8 = self.refiner is not None and self.refiner.config.cond8 > 0
            self.enroll_features(int(cat), *self.encoder.templates(images, masks, stride8))

    @torch.no_grad()
    def enroll_features(
        self, cat: int, feats: list, cells: list, feats8: list = (), cells8: list = ()
    ) -> None:
        """Enroll from template features and cell masks per scale (``Encoder.templates``; the
        stride-8 ones where the refiner matches templates at stride 8)."""
        feats = [f.float() for f in feats]
        cells = [c.float() for c in cells]
        # the template cells in the similarity products' dtype (the view means stay float32)
        query, raw = self.head.query(feats, cells), raw_query(feats, cells)
        self._queries[cat] = QueryFeatures(query.cells.to(self.dtype), query.views)
        self._raw[cat] = RawQuery(raw.cells.to(self.dtype), raw.views)
        if feats8:
            self._cells8[cat] = template_cells8(feats8, cells8).to(self.dtype)

    @torch.no_grad()
    def detect(
        self, image: np.ndarray, object_ids: list[int] | None = None, image_id: int | str = 0
    ) -> Detections:
        """Detections of the enrolled objects (or ``object_ids``) in one image, best first
        (ids ``0..N-1``, ``image_id`` as given)."""
        ids = self._check_ids(object_ids)
        rgb, _ = as_rgb(image, "image")
        h, w = rgb.shape[:2]
        if min(h, w) < MIN_SIDE:
            raise InputError(f"image is {w} x {h} px; at least {MIN_SIDE} px on each side needed")
        found: dict[int, list] = {}
        for fraction, shortest in zip(self.scales, pass_floors(self.scales), strict=True):
            scaled, s = resize_scene(rgb, round(SCENE_LONG_SIDE * fraction))
            feat8, feat = self.encoder.both(scaled)
            limit = None if self.top_k is None else REFINED_PER_KEPT * self.top_k
            for cat, boxes, head_score, feats, fit in self.candidates(feat, ids, feat8, limit):
                score = self._scored(head_score, feats) * fit
                if self.refiner is not None and len(score) > self.per_object:
                    top = np.argsort(-score, kind="stable")[: self.per_object]
                    boxes, score = boxes[top], score[top]
                mine = _long_side(boxes) / fraction >= shortest  # in the 960-px scene
                found.setdefault(cat, []).append((boxes[mine] / s, score[mine]))
        records = []
        for cat, parts in found.items():
            b, score = self._merged(parts)
            b = b.clip([0, 0, 0, 0], [w, h, w, h])
            records += [
                {
                    "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)],
                    "category_id": cat,
                    "score": float(v),
                    "image_id": image_id,
                }
                for (x0, y0, x1, y1), v in zip(b, score, strict=True)
                if x1 - x0 >= 1 and y1 - y0 >= 1
            ]
        records.sort(key=lambda r: -r["score"])
        return Detections.from_records(records[: self.top_k], "<detector>")

    def _merged(self, parts: list) -> tuple[np.ndarray, np.ndarray]:
        """One object's boxes (original image pixels) and scores over the scene scales, merged
        by NMS."""
        if len(parts) == 1:
            return parts[0]
        boxes = np.concatenate([b for b, _ in parts])
        score = np.concatenate([v for _, v in parts])
        keep = nms(boxes, score, self.nms_iou)[: self.per_object]
        return boxes[keep], score[keep]

    def _check_ids(self, object_ids) -> list[int]:
        ids = self.enrolled if object_ids is None else [int(i) for i in object_ids]
        if not ids:
            raise InputError("no objects enrolled: enroll at least one object before detecting")
        unknown = [i for i in ids if i not in self._queries]
        if unknown:
            raise InputError(f"object ids not enrolled: {unknown[:5]}")
        return ids

    @torch.no_grad()
    def kept_boxes(self, feat: torch.Tensor, ids: list[int]):
        """Per object: the heads' NMS-kept boxes ``[n x 4]`` (pixels of the encoded image),
        their scores ``[n]`` and the object's maps ``[3 x H x W]`` (part and view similarity,
        objectness: the refiner's conditioning), from encoder features ``[1 x C x H x W]``."""
        unit, base = self.head.scene(feat)
        raw_unit = F.normalize(feat[0].float(), dim=0)
        # with a refiner, the per-object cut comes after refitting (detect), from as many boxes
        # as without a smaller per_object, so that a smaller cut keeps the same best boxes
        kept = self.per_object if self.refiner is None else max(self.per_object, PER_OBJECT)
        for start in range(0, len(ids), 16):
            chunk = ids[start : start + 16]
            raw = self.head(unit, base, [self._queries[i] for i in chunk])
            score, boxes = decode(raw)
            for cat, sc, bx, r in zip(chunk, score, boxes, raw, strict=True):
                sc, bx = sc.flatten().numpy(), bx.reshape(-1, 4).numpy()
                order = np.argsort(-sc, kind="stable")[: 4 * PER_OBJECT]  # any per_object
                order = order[sc[order] >= self.score_floor]
                keep = order[nms(bx[order], sc[order], self.nms_iou)[:kept]]
                if not len(keep):
                    continue
                maps = torch.cat([similarity_maps(raw_unit, self._raw[cat]), torch.sigmoid(r[:1])])
                yield cat, bx[keep], sc[keep], maps

    @torch.no_grad()
    def candidates(
        self,
        feat: torch.Tensor,
        ids: list[int],
        feat8: torch.Tensor | None = None,
        limit: int | None = None,
    ):
        """Per object: kept boxes ``[n x 4]`` (pixels of the encoded image), head scores
        ``[n]``, re-scoring features ``[n x 3]`` and fits ``[n]``, from encoder features ``[1 x
        C x H x W]``. With the stride-8 features ``feat8`` and a refiner, the boxes are
        refitted, their fit is the refiner's IoU for the refitted box (1 otherwise), and NMS
        keeps them again in the order of head score times fit; with ``limit``, only the
        ``limit`` best boxes over all objects (by their score before refitting) are refitted
        and kept."""
        integral = integral_image(feat[0].float())
        if self.refiner is None or feat8 is None:
            for cat, boxes, score, maps in self.kept_boxes(feat, ids):
                feats = box_features(maps[:2], integral, self._raw[cat], boxes)
                yield cat, boxes, score, feats, np.ones(len(boxes), np.float32)
            return
        kept = list(self.kept_boxes(feat, ids))
        if limit is not None and sum(len(k[1]) for k in kept) > limit:
            # the scores before refitting, only to choose what is refitted
            before = [
                self._scored(score, box_features(maps[:2], integral, self._raw[cat], boxes))
                for cat, boxes, score, maps in kept
            ]
            floor = np.sort(np.concatenate(before))[::-1][limit - 1]
            kept = [
                (cat, boxes[b >= floor], score[b >= floor], maps)
                for (cat, boxes, score, maps), b in zip(kept, before, strict=True)
                if (b >= floor).any()
            ]
        f8 = feat8[0].float()
        unit8 = F.normalize(f8, dim=0) if self.refiner.config.cond8 else None
        for cat, boxes, score, maps in kept:
            boxes, fit = refit(self.refiner, self.inputs8(f8, unit8, cat), maps, boxes)
            keep = nms(boxes, score * fit, self.nms_iou)
            boxes, score, fit = boxes[keep], score[keep], fit[keep]
            yield cat, boxes, score, box_features(maps[:2], integral, self._raw[cat], boxes), fit

    def _scored(self, head_score: np.ndarray, feats: np.ndarray) -> np.ndarray:
        """The re-scored score of boxes (the head's where the weights carry no re-scoring)."""
        return self.rescorer(head_score, feats) if self.rescorer else head_score

    def inputs8(self, f8: torch.Tensor, unit8: torch.Tensor | None, cat: int):
        """The refiner's stride-8 input for one object, as a function of the boxes it refits:
        the scene's features (where it sees them), then the object's stride-8 template
        similarity (where it uses it; computed under the boxes' windows only)."""
        config = self.refiner.config
        part = PartMap8(unit8, self._cells8[cat], config) if config.cond8 else None

        def of(boxes: torch.Tensor) -> torch.Tensor:
            parts = [f8] if config.c8 else []
            if part is not None:
                parts.append(part.for_boxes(boxes))
            return torch.cat(parts)

        return of


def pass_floors(scales: tuple[float, ...]) -> list[float]:
    """Per scene pass (``scales``, fractions of the 960-px scene), the shortest long side of the
    boxes it keeps, in the 960-px scene: the largest pass keeps every box; a smaller pass is for what
    the largest cannot match, the boxes at least the largest template (``TEMPLATE_SCALES[0]``)
    long in the largest pass's frame. (Handing each size to one pass instead, the largest
    keeping only what is smaller than a template in its frame, lost most of what the twice-size
    pass found on LM-O val: its boxes of objects 96-150 px long fit better than the full-size
    pass's, beyond the largest template.)"""
    top = max(scales)
    return [0.0 if f == top else TEMPLATE_SCALES[0] / top for f in scales]


def _long_side(boxes: np.ndarray) -> np.ndarray:
    return np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])


def weights_state(weights: str | Path) -> dict:
    """The saved state of detector weights, by name (``WEIGHTS``) or a file written by
    ``export-detector``: ``config``, ``model`` (the heads), ``rescore``."""
    return load_checkpoint(resolve_weights(weights, "flowverify.detect", WEIGHTS, "detector"))


def rotated(images: list, masks: list, rotations: tuple[int, ...]) -> tuple[list, list]:
    """Every template view turned by each angle of ``rotations`` (multiples of 90 degrees,
    counter-clockwise; 0 keeps the view as it is), views first within each angle."""
    out_images, out_masks = [], []
    for r in rotations:
        k = (r // 90) % 4
        out_images += [np.ascontiguousarray(np.rot90(im, k)) for im in images]
        out_masks += [np.ascontiguousarray(np.rot90(m, k)) for m in masks]
    return out_images, out_masks


ENCODER_WEIGHTS = "efficientnet-lite0"  # the encoder graph's weights (tuned blocks: a suffix)


def state_digest(state: dict) -> str:
    """A sha256 of a state dict's names and values (float32 bytes)."""
    import hashlib

    digest = hashlib.sha256()
    for key in sorted(state):
        digest.update(key.encode())
        digest.update(state[key].detach().float().contiguous().numpy().tobytes())
    return digest.hexdigest()


def encoder_graph(encoder: Encoder, runtime: str) -> Graph:
    """The detector's encoder as an exported graph on ``runtime``, built on first use."""

    name = ENCODER_WEIGHTS
    if encoder.tuned is not None:  # the graph of these tuned blocks, cached apart
        name = f"{name}-tuned-{state_digest(encoder.tuned['model'])[:16]}"

    def build(folder):
        export(encoder, "detector", folder, name, None)

    folder = cached_export("detector", build, name, None)
    return Graph(folder / read_manifest(folder)["graphs"]["encoder"]["file"], runtime)
