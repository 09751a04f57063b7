"""Verifying detections on images: FlowVerify (FlowMatchNet) and SIFTVerify (paper Appendix D).

``Verifier(objects, matcher="flowmatchnet" | "sift" | "xfeat", config=...)``; ``verifier.verify(image,
detections)`` gives one :class:`Verdict` per detection: per-test scores per viewpoint, the best
viewpoint, the verdict and the reasons. A detection that cannot be verified (box outside the
image, unknown object, too few correspondences) gets ``passed=False`` and a reason, never an
exception.

FlowVerify tests: SimObj, FColor, FRigid, FPrec, FRec (paper thresholds 0.0, 0.5, 0.9, 0.9, 0.3).
SIFTVerify tests: SimObj, SMatches = min(#ratio-test matches / 300, 1), SPrecision = share of
matched crop keypoints inside the box (thresholds 0.0, 0.1, 0.9).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import detections_from_records
from flowverify.formats.templates import TemplateObject
from flowverify.io import read_image, read_mask
from flowverify.verify.crop import CropError, square_crop
from flowverify.verify.flow_tests import flow_scores
from flowverify.verify.simobj import SimObjConfig, simobj_scores

FLOW_TESTS = ("SimObj", "FColor", "FRigid", "FPrec", "FRec")
SIFT_TESTS = ("SimObj", "SMatches", "SPrecision")
SIFT_MATCH_NORMALISER = 300
SPARSE_MATCHERS = ("sift", "xfeat")  # verified with the SIFTVerify tests


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds (pass: strictly above) and method settings; the paper's values by default."""

    simobj: float = 0.0
    color: float = 0.5
    rigidity: float = 0.9
    precision: float = 0.9
    recall: float = 0.3
    smatches: float = 0.1
    sprecision: float = 0.9
    simobj_iou: float = 0.5
    rigidity_method: str = "plain"
    rigidity_threshold_px: float = 2.0  # at 256-px crop resolution
    refine_top_k: int | None = None
    seed: int = 0

    @classmethod
    def from_dict(cls, overrides: dict) -> VerifyConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise InputError(f"unknown verify settings {unknown}; known: {sorted(known)}")
        return cls(**overrides)

    def thresholds(self, matcher: str) -> dict[str, float]:
        if matcher in SPARSE_MATCHERS:
            return {"SimObj": self.simobj, "SMatches": self.smatches, "SPrecision": self.sprecision}
        return {
            "SimObj": self.simobj,
            "FColor": self.color,
            "FRigid": self.rigidity,
            "FPrec": self.precision,
            "FRec": self.recall,
        }


@dataclass
class Verdict:
    """One detection's verification: ``scores {test: [V floats]}``, best viewpoint, verdict, reasons."""

    scores: dict[str, list[float]]
    best_viewpoint: int
    passed: bool
    reasons: list[str] = field(default_factory=list)
    # with Verifier(keep_matches=True): the crop and the best viewpoint's correspondences
    crop: np.ndarray | None = None
    matches: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class EnrolledObject:
    """An object's template viewpoints in memory: RGB images and boolean masks."""

    category_id: int
    name: str
    images: list[np.ndarray]
    masks: list[np.ndarray]


def viewpoint_subset(available: int, wanted: int | None) -> list[int]:
    """Indices of ``wanted`` equally spaced viewpoints out of ``available`` (all when None or
    not fewer)."""
    if not wanted or wanted >= available:
        return list(range(available))
    return np.unique(
        np.round(np.linspace(0, available, wanted, endpoint=False)).astype(int)
    ).tolist()


def load_objects(
    objects: list[TemplateObject], root: str | os.PathLike, viewpoints: int | None = None
) -> dict[int, EnrolledObject]:
    """Read every object's template images and masks (paths relative to ``root``); with
    ``viewpoints``, keep that many equally spaced viewpoints."""
    out = {}
    for obj in objects:
        idx = viewpoint_subset(obj.num_viewpoints, viewpoints)
        images, masks = [], []
        for i in idx:
            images.append(read_image(Path(root) / obj.image_files[i]))
            m = read_mask(Path(root) / obj.mask_files[i])
            if m is None:
                raise InputError(
                    f"object {obj.category_id} ({obj.category_name}): cannot read mask",
                    str(Path(root) / obj.mask_files[i]),
                )
            if m.shape != images[-1].shape[:2] or not (m > 0).any():
                raise InputError(
                    f"object {obj.category_id}: mask is empty or not the size of its image",
                    obj.mask_files[i],
                )
            masks.append(m > 0)
        out[obj.category_id] = EnrolledObject(obj.category_id, obj.category_name, images, masks)
    return out


class Verifier:
    """FlowVerify or SIFTVerify over enrolled objects; template features are cached."""

    def __init__(
        self,
        objects: dict[int, EnrolledObject],
        matcher: str = "flowmatchnet",
        config: VerifyConfig = VerifyConfig(),
        net=None,
        keep_matches: bool = False,
    ):
        if matcher not in ("flowmatchnet", *SPARSE_MATCHERS):
            raise InputError(f"unknown matcher {matcher!r}: use flowmatchnet, sift or xfeat")
        self.objects, self.matcher, self.config = objects, matcher, config
        self.keep_matches = keep_matches
        self.tests = FLOW_TESTS if matcher == "flowmatchnet" else SIFT_TESTS
        self.thresholds = config.thresholds(matcher)
        self._cache: dict[int, list] = {}
        if matcher == "flowmatchnet":
            from flowverify.match.api import FlowMatchNet

            self.net = net or FlowMatchNet.from_pretrained()
        elif matcher == "sift":
            from flowverify.match.baselines import SiftMatcher

            self.sparse = SiftMatcher(seed=config.seed)
        else:
            from flowverify.match.baselines import XFeatMatcher

            self.sparse = XFeatMatcher()

    def _templates(self, cat: int) -> list:
        if cat not in self._cache:
            obj = self.objects[cat]
            if self.matcher == "flowmatchnet":
                self._cache[cat] = [
                    self.net.prepare_template(i, m)
                    for i, m in zip(obj.images, obj.masks, strict=True)
                ]
            else:
                self._cache[cat] = [
                    self.sparse.describe(i, m) for i, m in zip(obj.images, obj.masks, strict=True)
                ]
        return self._cache[cat]

    def prepare(self, category_ids) -> None:
        """Compute and cache the templates of these objects now (otherwise on first use)."""
        for cat in category_ids:
            if cat in self.objects:
                self._templates(int(cat))

    def verify(self, image: np.ndarray, detections: list[dict]) -> list[Verdict]:
        """Verify the detections of one image (``{bbox [x,y,w,h], category_id, score}`` dicts)."""
        if not detections:
            return []
        records = [dict(d, image_id=0, id=i) for i, d in enumerate(detections)]
        simobj = simobj_scores(
            detections_from_records(records, "<image>"), SimObjConfig(iou=self.config.simobj_iou)
        )
        return [
            self._verify_one(image, d, float(s)) for d, s in zip(detections, simobj, strict=True)
        ]

    def _verify_one(self, image: np.ndarray, det: dict, simobj: float) -> Verdict:
        cat = int(det["category_id"])
        empty = {t: [] for t in self.tests}
        if cat not in self.objects:
            return Verdict(empty, -1, False, [f"unknown object id {cat}"])
        try:
            crop, frame = square_crop(image, det["bbox"])
        except CropError as exc:
            return Verdict(empty, -1, False, [str(exc)])
        templates = self._templates(cat)
        obj = self.objects[cat]
        v = len(templates)
        scores = {t: [0.0] * v for t in self.tests}
        scores["SimObj"] = [simobj] * v
        notes: list[str] = []
        pairs: list = [None] * v
        if self.matcher == "flowmatchnet":
            try:
                matches = self.net.match_prepared(
                    templates, crop, refine_top_k=self.config.refine_top_k
                )
            except InputError as exc:
                return Verdict(empty, -1, False, [str(exc)])
            for i, m in enumerate(matches):
                try:
                    s, reason = flow_scores(
                        obj.images[i],
                        crop,
                        m.template_xy,
                        m.crop_xy,
                        frame.box_in_crop,
                        self.config.rigidity_method,
                        self.config.rigidity_threshold_px,
                        self.config.seed,
                    )
                except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:  # never crash a batch
                    notes.append(f"viewpoint {i}: scoring failed ({type(exc).__name__})")
                    continue
                for k, val in s.items():
                    scores[k][i] = val
                pairs[i] = (m.template_xy, m.crop_xy)
                if reason:
                    notes.append(f"viewpoint {i}: {reason}")
        else:
            crop_desc = self.sparse.describe(crop)
            bx, by, bw, bh = frame.box_in_crop
            for i, t in enumerate(templates):
                a, b = self.sparse.match(t, crop_desc)
                pairs[i] = (a, b)
                scores["SMatches"][i] = min(len(b) / SIFT_MATCH_NORMALISER, 1.0)
                inside = (
                    (b[:, 0] >= bx) & (b[:, 0] <= bx + bw) & (b[:, 1] >= by) & (b[:, 1] <= by + bh)
                )
                scores["SPrecision"][i] = float(inside.mean()) if len(b) else 0.0
        margins = np.array(
            [[scores[t][i] - self.thresholds[t] for t in self.tests] for i in range(v)]
        )
        passing = (margins > 0).all(axis=1)
        best = (
            int(np.flatnonzero(passing)[0])
            if passing.any()
            else int(np.argmax(margins.min(axis=1)))
        )
        reasons = [
            f"{t} {scores[t][best]:.3f} <= {self.thresholds[t]:g}"
            for t in self.tests
            if scores[t][best] <= self.thresholds[t]
        ]
        if not passing.any() and notes:
            reasons += notes[:3]
        if self.keep_matches:
            return Verdict(scores, best, bool(passing.any()), reasons, crop, pairs[best])
        return Verdict(scores, best, bool(passing.any()), reasons)
