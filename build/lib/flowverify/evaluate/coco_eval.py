"""COCO bounding-box evaluation under the paper's protocol (§5), exact to pycocotools.

Protocol: IoU threshold 0.5, at most 100 detections per image and category, area range "all",
101 recall points. Per class the interpolated precision curve; classes without (non-crowd)
ground truth are dropped; **mAP** is the mean of the class-averaged curve and **max precision**
its left end (precision at recall 0).

Why not call pycocotools directly: threshold search re-ranks the same detections thousands of
times. Matching depends only on the order of detections, so the IoU matrices are computed once
(:class:`CocoEvaluator`) and each re-ranking costs one greedy matching pass. The algorithm
follows ``COCOeval.evaluateImg`` / ``accumulate`` step by step, including its tie-breaking
(stable sort by score within an image, images in sorted-id order across them) and one quirk:
a match to a ground-truth annotation whose id is 0 counts as a false positive, because
pycocotools stores the matched id and tests it for truth. Tests compare both to 1e-9.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections, GroundTruth
from flowverify.geometry import iou_matrix_coco

RECALL_THRESHOLDS = np.linspace(0.0, 1.0, 101)
_AREA_ALL = (0.0, 1e5**2)


@dataclass(frozen=True)
class EvalConfig:
    """The evaluation protocol: IoU threshold, per-image cap, and categories (None: all with GT)."""

    iou: float = 0.5
    max_dets: int = 100
    cat_ids: tuple[int, ...] | None = None


@dataclass
class EvalResult:
    """Figures of one evaluation.

    ``curve [101]``: class-averaged interpolated precision at ``RECALL_THRESHOLDS``;
    ``per_class``: ``{cat_id: {"ap", "max_precision", "num_gt", "num_dets", "curve"}}`` for the
    classes kept; ``dropped``: requested classes without ground truth.
    """

    map: float
    max_precision: float
    curve: np.ndarray
    per_class: dict[int, dict]
    dropped: list[int] = field(default_factory=list)

    def precision_at_recall(self, recall: float) -> float:
        """Class-averaged interpolated precision at the first recall point >= ``recall``."""
        index = int(np.searchsorted(RECALL_THRESHOLDS, recall - 1e-12, side="left"))
        return float(self.curve[min(index, len(self.curve) - 1)])

    def to_json(self, names: dict[int, str] | None = None) -> dict:
        names = names or {}
        per_class = {}
        for cat, row in self.per_class.items():
            item = {k: v for k, v in row.items() if k != "curve"}
            if cat in names:
                item["name"] = names[cat]
            per_class[str(cat)] = item
        return {
            "map": self.map,
            "max_precision": self.max_precision,
            "per_class": per_class,
            "dropped_classes": self.dropped,
        }


def _sort_key(value):
    # pycocotools sorts image ids with sorted(); this key agrees on homogeneous ids and does not
    # fail on a mix of ints and strings.
    return (isinstance(value, str), value)


@dataclass(frozen=True)
class MatchFlags:
    """Per-detection matching outcome, ``[N] bool`` each, aligned with the detections.

    ``tp``: matched to a ground-truth box (a true positive); ``ignored``: matched to a crowd box
    (neither true nor false); ``evaluated``: in an evaluated class and within the per-image cap.
    An evaluated detection that is neither ``tp`` nor ``ignored`` is a false positive.
    """

    tp: np.ndarray
    ignored: np.ndarray
    evaluated: np.ndarray


@dataclass
class _Group:
    """Ground truth of one (image, category) that some detection overlaps enough to match."""

    slots: np.ndarray  # positions of the group's detections in the class arrays, file order
    ious: np.ndarray  # [D x G], G in pycocotools' order (non-ignored first)
    gt_ignore: np.ndarray  # [G] bool
    gt_crowd: np.ndarray  # [G] bool
    gt_id_zero: np.ndarray  # [G] bool


@dataclass
class _Class:
    """One category's detections (file order) and its matchable groups, prepared once."""

    det_index: np.ndarray  # [n] indices into Detections
    group: np.ndarray  # [n] dense id of the (image, category) group, ordered by image rank
    image_rank: np.ndarray  # [n] rank of the image id in sorted order
    area_out: np.ndarray  # [n] bool: box area outside the "all" range
    matchable: dict[int, _Group]  # group id -> group whose detections need greedy matching
    num_gt: int


class CocoEvaluator:
    """Evaluate one set of detections under any number of re-scorings.

    ``CocoEvaluator(gt, dets, config).evaluate(scores)`` gives the :class:`EvalResult` that
    pycocotools gives for ``dets`` with their scores replaced by ``scores [N]`` (default: the
    detector's own). Detections that overlap no ground truth enough are false positives in any
    order, so only the groups with a possible match run the greedy loop.
    """

    def __init__(self, gt: GroundTruth, dets: Detections, config: EvalConfig = EvalConfig()):
        if not 0.0 < config.iou <= 1.0:
            raise InputError(f"IoU threshold must be in (0, 1], got {config.iou}")
        if config.max_dets < 1:
            raise InputError(f"max_dets must be >= 1, got {config.max_dets}")
        self.gt, self.dets, self.config = gt, dets, config
        self._thr = min(config.iou, 1 - 1e-10)
        if config.cat_ids is None:
            cats = sorted(gt.category_ids)
        else:
            unknown = [c for c in config.cat_ids if c not in gt.category_ids]
            if unknown:
                raise InputError(f"category ids {unknown} are unknown to the ground truth", gt.path)
            cats = list(dict.fromkeys(config.cat_ids))
        self.cat_ids = cats
        self.classes = {cat: self._prepare_class(cat) for cat in cats}
        self.dropped = [c for c in cats if self.classes[c].num_gt == 0]
        if len(self.dropped) == len(cats):
            raise InputError("none of the evaluated categories has ground truth", gt.path)
        zero_id = sorted({int(c) for c in gt.ann_category_ids[gt.ann_ids == 0]} & set(cats))
        if zero_id:
            warnings.warn(
                f"{gt.path}: an annotation with id 0 in categories {zero_id}; pycocotools (and so this "
                "evaluator) counts a match to it as a false positive",
                stacklevel=2,
            )

    def _prepare_class(self, cat: int) -> _Class:
        gt, dets = self.gt, self.dets
        ranks = getattr(self, "_image_rank", None)
        if ranks is None:
            ranks = {img: r for r, img in enumerate(sorted(gt.image_ids, key=_sort_key))}
            self._image_rank = ranks
            self._gt_ignored = (
                gt.ann_iscrowd | (gt.ann_area < _AREA_ALL[0]) | (gt.ann_area > _AREA_ALL[1])
            )
        det_index = np.flatnonzero(dets.category_ids == cat)
        img_rank = np.asarray([ranks[dets.image_ids[i]] for i in det_index], dtype=np.int64)
        # Groups numbered by image rank, so sorting by group id is sorting by image.
        uniq, group = np.unique(img_rank, return_inverse=True)
        gt_index = np.flatnonzero(gt.ann_category_ids == cat)
        gt_rank = np.asarray([ranks[gt.ann_image_ids[j]] for j in gt_index], dtype=np.int64)
        num_gt = int(np.count_nonzero(~self._gt_ignored[gt_index]))
        boxes = dets.boxes_xywh[det_index]
        area = boxes[:, 2] * boxes[:, 3]
        matchable: dict[int, _Group] = {}
        order = np.argsort(gt_rank, kind="mergesort")
        gt_index, gt_rank = gt_index[order], gt_rank[order]
        starts = np.searchsorted(gt_rank, uniq, side="left")
        stops = np.searchsorted(gt_rank, uniq, side="right")
        for g, (a, b) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
            if a == b:
                continue
            g_idx = gt_index[a:b]
            g_ign = self._gt_ignored[g_idx]
            g_idx, g_ign = (
                g_idx[np.argsort(g_ign, kind="mergesort")],
                np.sort(g_ign, kind="mergesort"),
            )
            slots = np.flatnonzero(group == g)
            crowd = gt.ann_iscrowd[g_idx]
            ious = iou_matrix_coco(boxes[slots], gt.ann_boxes_xywh[g_idx], crowd)
            if (ious >= self._thr).any():
                matchable[g] = _Group(slots, ious, g_ign, crowd, gt.ann_ids[g_idx] == 0)
        return _Class(
            det_index=det_index,
            group=group.astype(np.int64),
            image_rank=img_rank,
            area_out=(area < _AREA_ALL[0]) | (area > _AREA_ALL[1]),
            matchable=matchable,
            num_gt=num_gt,
        )

    def _match(
        self, group: _Group, local: np.ndarray, tp: np.ndarray, ign: np.ndarray, out: np.ndarray
    ) -> None:
        """Greedy matching of ``COCOeval.evaluateImg``: detections ``local`` (positions in the
        group, best first) are written to ``tp``/``ign`` at ``out`` (their class positions)."""
        g_ign, g_crowd, g_zero = (
            group.gt_ignore.tolist(),
            group.gt_crowd.tolist(),
            group.gt_id_zero.tolist(),
        )
        taken = [False] * len(g_ign)
        for d, row in zip(out.tolist(), group.ious[local].tolist(), strict=True):
            best, m = self._thr, -1
            for g, value in enumerate(row):
                if taken[g] and not g_crowd[g]:
                    continue
                if m > -1 and not g_ign[m] and g_ign[g]:
                    break
                if value < best:
                    continue
                best, m = value, g
            if m > -1:
                taken[m] = True
                ign[d] = g_ign[m]
                tp[d] = not g_zero[m]

    def evaluate(self, scores: np.ndarray | None = None) -> EvalResult:
        """Evaluate with ``scores [N]`` (aligned with the detections) as the ranking scores."""
        scores = self.dets.scores if scores is None else np.asarray(scores, dtype=np.float64)
        if scores.shape != (len(self.dets),):
            raise ValueError(f"scores must have shape ({len(self.dets)},), got {scores.shape}")
        per_class: dict[int, dict] = {}
        for cat in self.cat_ids:
            cls = self.classes[cat]
            if cls.num_gt == 0:
                continue
            curve, n_kept = self._class_curve(cls, scores[cls.det_index])
            per_class[cat] = {
                "ap": float(curve.mean()),
                "max_precision": float(curve[0]),
                "num_gt": cls.num_gt,
                "num_dets": n_kept,
                "curve": curve,
            }
        mean_curve = np.mean(np.stack([row["curve"] for row in per_class.values()]), axis=0)
        return EvalResult(
            map=float(mean_curve.mean()),
            max_precision=float(mean_curve[0]),
            curve=mean_curve,
            per_class=per_class,
            dropped=list(self.dropped),
        )

    def match(self, scores: np.ndarray | None = None) -> MatchFlags:
        """Per-detection outcome of the matching under ``scores`` (see :class:`MatchFlags`)."""
        scores = self.dets.scores if scores is None else np.asarray(scores, dtype=np.float64)
        n = len(self.dets)
        tp, ign, kept = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        for cat in self.cat_ids:
            cls = self.classes[cat]
            c_tp, c_ign, c_keep = self._class_flags(cls, scores[cls.det_index])
            tp[cls.det_index], ign[cls.det_index], kept[cls.det_index] = c_tp, c_ign, c_keep
        return MatchFlags(tp & ~ign, ign, kept)

    def _class_flags(self, cls: _Class, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``COCOeval.evaluateImg`` for one class: (matched, ignored, within the per-image cap)."""
        n = len(s)
        pos = np.arange(n)
        # Within an image: stable sort by score (ties keep file order), then the per-image cap.
        order = np.lexsort((pos, -s, cls.group))
        grp = cls.group[order]
        first = np.r_[0, np.flatnonzero(np.diff(grp)) + 1] if n else np.zeros(0, dtype=np.int64)
        counts = np.diff(np.r_[first, n])
        rank = pos - np.repeat(first, counts)
        tp = np.zeros(n, dtype=bool)
        ign = np.zeros(n, dtype=bool)
        group_start = dict(zip(grp[first].tolist(), first.tolist(), strict=True))
        cap = self.config.max_dets
        for g, group in cls.matchable.items():
            a = group_start[g]
            ranked = order[a : a + min(len(group.slots), cap)]
            local = np.searchsorted(group.slots, ranked)
            self._match(group, local, tp, ign, ranked)
        keep = np.zeros(n, dtype=bool)
        keep[order[rank < cap]] = True
        ign |= ~tp & cls.area_out
        return tp, ign, keep

    def _class_curve(self, cls: _Class, s: np.ndarray) -> tuple[np.ndarray, int]:
        """``COCOeval.accumulate`` for one class: the 101-point interpolated precision curve."""
        if len(s) == 0:
            return np.zeros(len(RECALL_THRESHOLDS)), 0
        tp, ign, keep = self._class_flags(cls, s)
        # Across images: stable sort by score over images in sorted-id order.
        k = np.flatnonzero(keep)
        final = k[np.lexsort((k, cls.image_rank[k], -s[k]))]
        tps = tp[final] & ~ign[final]
        fps = ~tp[final] & ~ign[final]
        tp_sum = np.cumsum(tps).astype(float)
        fp_sum = np.cumsum(fps).astype(float)
        rc = tp_sum / cls.num_gt
        pr = tp_sum / (fp_sum + tp_sum + np.spacing(1))
        pr = np.maximum.accumulate(pr[::-1])[::-1]
        idx = np.searchsorted(rc, RECALL_THRESHOLDS, side="left")
        q = np.zeros(len(RECALL_THRESHOLDS))
        valid = idx < len(final)
        q[valid] = pr[idx[valid]]
        return q, len(final)

    def gt_per_image(self) -> dict:
        """Number of non-ignored ground-truth boxes of the evaluated classes, per image id."""
        counts = dict.fromkeys(self.gt.image_ids, 0)
        cats = set(self.cat_ids)
        for img, cat, ignored in zip(
            self.gt.ann_image_ids,
            self.gt.ann_category_ids.tolist(),
            self._gt_ignored.tolist(),
            strict=True,
        ):
            if cat in cats and not ignored:
                counts[img] += 1
        return counts


def evaluate(gt: GroundTruth, dets: Detections, config: EvalConfig = EvalConfig()) -> EvalResult:
    """Evaluate ``dets`` against ``gt`` under the paper's protocol (one call, detector scores)."""
    return CocoEvaluator(gt, dets, config).evaluate()
