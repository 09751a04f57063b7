"""Learn-then-Test calibration of an acceptance rule for a precision target (Angelopoulos et al.,
"Learn then Test", 2021), with images as the exchangeable unit.

For the rule at level k, image i contributes ``N_ik`` accepted detections of which ``FP_ik`` are
false. Precision ``E[TP] / E[N] >= target`` is ``E[FP - a N] <= 0`` with ``a = 1 - target``, so
each image's loss is ``L_ik = (FP_ik - a N_ik + a M) / M`` in [0, 1] (``N_ik <= M``, the per-image
cap) and the null "level k misses the target" is ``E[L_k] > a``. Detections within an image are
dependent (one object, many boxes); images are not, which is why the unit is the image and a
per-detection binomial test would be invalid.

Fixed-sequence testing walks the levels from strict to loose and stops at the first null it
cannot reject. A strict rule accepts almost nothing, and no data can certify an empty rule, so
the walk starts at ``starts`` points spread over the family, each at level ``delta / starts``
(Bonferroni over the walks): the family-wise error stays below ``delta``, and the loosest level
rejected by any walk is certified: with probability >= 1 - delta over the calibration images,
its precision on new images from the same distribution is >= target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.certify.bounds import PVALUES
from flowverify.certify.rule import AcceptanceFamily, image_positions
from flowverify.errors import InputError
from flowverify.rule import rerank_scores


@dataclass
class LevelCounts:
    """Per-image outcomes of every level: ``accepted``/``false_pos`` ``[I x K] int``, ``gt [I]``."""

    images: list
    accepted: np.ndarray
    false_pos: np.ndarray
    gt: np.ndarray

    def subset(self, rows: np.ndarray) -> LevelCounts:
        return LevelCounts(
            [self.images[i] for i in rows], self.accepted[rows], self.false_pos[rows], self.gt[rows]
        )

    def precision_recall(self, level: int) -> tuple[float, float, int]:
        """Pooled precision (1.0 when nothing is accepted), recall and number accepted at ``level``."""
        if level < 0:
            return 1.0, 0.0, 0
        n = int(self.accepted[:, level].sum())
        tp = n - int(self.false_pos[:, level].sum())
        total_gt = int(self.gt.sum())
        return (tp / n if n else 1.0), (tp / total_gt if total_gt else 0.0), n


def level_counts(
    family: AcceptanceFamily,
    image_ids: list,
    det_image_ids: list,
    scores: np.ndarray,
    passed: np.ndarray,
    eligible: np.ndarray,
    tp: np.ndarray,
    ignored: np.ndarray,
    gt_per_image: dict,
) -> LevelCounts:
    """Count, per image and level, the accepted detections and the false ones among them.

    ``tp``/``ignored`` must come from matching in re-ranked order (verified first), the order in
    which the levels accept; crowd-matched (ignored) detections take a slot but count neither way.
    """
    k_total = family.num_levels
    index = {img: i for i, img in enumerate(image_ids)}
    rows = np.asarray([index[i] for i in det_image_ids], dtype=np.int64)
    pos = image_positions(det_image_ids, rerank_scores(scores, passed), eligible)
    enters = family.entry_level(scores, passed)
    counted = eligible & ~ignored & (pos <= family.max_per_image) & (enters < k_total)
    accepted = np.zeros((len(image_ids), k_total), dtype=np.int64)
    false_pos = np.zeros_like(accepted)
    np.add.at(accepted, (rows[counted], enters[counted]), 1)
    fp = counted & ~tp
    np.add.at(false_pos, (rows[fp], enters[fp]), 1)
    gt = np.asarray([gt_per_image.get(img, 0) for img in image_ids], dtype=np.int64)
    return LevelCounts(
        list(image_ids), np.cumsum(accepted, axis=1), np.cumsum(false_pos, axis=1), gt
    )


@dataclass
class LTTResult:
    """The certified level (-1: none), the levels each walk rejected, and the p-values computed."""

    level: int
    rejected: list[int]
    pvalues: dict[int, float]


def fixed_sequence(
    counts: LevelCounts,
    max_per_image: int,
    target: float,
    delta: float,
    bound: str = "wsr",
    starts: int = 8,
    seed: int = 0,
) -> LTTResult:
    """Multi-start fixed-sequence testing over the levels (strict to loose); see module docs."""
    if not 0.0 < target < 1.0:
        raise InputError(f"target precision must be in (0, 1), got {target}")
    if not 0.0 < delta < 1.0:
        raise InputError(f"delta must be in (0, 1), got {delta}")
    if bound not in PVALUES:
        raise InputError(f"unknown bound {bound!r}: use one of {sorted(PVALUES)}")
    pvalue = PVALUES[bound]
    a = 1.0 - target
    k_total = counts.accepted.shape[1]
    if not 1 <= starts <= k_total:
        raise InputError(f"starts must be in 1..{k_total} (the family's levels), got {starts}")
    start_points = np.unique(np.rint(np.linspace(0, k_total - 1, starts)).astype(int)).tolist()
    level_delta = delta / len(start_points)
    pvalues: dict[int, float] = {}
    rejected: set[int] = set()
    for s in start_points:
        for k in range(s, k_total):
            if k not in pvalues:
                losses = (
                    counts.false_pos[:, k] - a * counts.accepted[:, k] + a * max_per_image
                ) / max_per_image
                pvalues[k] = pvalue(losses, a, level_delta, seed)
            if pvalues[k] > level_delta:
                break
            rejected.add(k)
    return LTTResult(max(rejected) if rejected else -1, sorted(rejected), pvalues)


@dataclass
class Certificate:
    """What ``calibrate`` certifies (or fails to), in data and in words."""

    certified: bool
    level: int
    target: float
    delta: float
    bound: str
    calibration: dict
    best_certifiable: float | None
    rule: dict
    text: str


def best_certifiable_precision(
    counts: LevelCounts, max_per_image: int, delta: float, bound: str, starts: int, seed: int
) -> float | None:
    """Highest target on a 0.005 grid (0.005 .. 0.995) that some level certifies; None if none.

    Choosing the target after seeing this number voids the guarantee: it is a guide for the
    next calibration set, not a certificate.
    """
    for target in np.round(np.arange(0.995, 0.0049, -0.005), 3):
        if (
            fixed_sequence(counts, max_per_image, float(target), delta, bound, starts, seed).level
            >= 0
        ):
            return float(target)
    return None


def calibrate(
    counts: LevelCounts,
    family: AcceptanceFamily,
    target: float,
    delta: float,
    bound: str = "wsr",
    starts: int = 8,
    seed: int = 0,
    rule_words: str = "",
) -> Certificate:
    """Certify the loosest level whose precision is >= ``target`` with probability >= 1 - delta."""
    result = fixed_sequence(counts, family.max_per_image, target, delta, bound, starts, seed)
    precision, recall, n_acc = counts.precision_recall(result.level)
    best = best_certifiable_precision(counts, family.max_per_image, delta, bound, starts, seed)
    calibration = {
        "images": len(counts.images),
        "ground_truth": int(counts.gt.sum()),
        "accepted": n_acc,
        "precision": precision,
        "recall": recall,
    }
    n = len(counts.images)
    if result.level >= 0:
        rule = family.describe(result.level)
        how = "passes verification" if rule["verified_only"] else "passes verification or"
        cut = (
            f"{how} with detector score >= {rule['min_detector_score']:g}"
            if rule["verified_only"]
            else (f"{how} has detector score >= {rule['min_detector_score']:g}")
        )
        text = (
            f"With probability at least {1 - delta:.0%} over the draw of the {n} calibration images, at least "
            f"{target:.1%} of the detections this rule accepts on new images from the same distribution are "
            f"correct (IoU >= 0.5 with an unmatched object of the detected class). Rule: accept a detection "
            f"that {cut}{rule_words}, at most {family.max_per_image} per image, first in re-ranked order. On the "
            f"calibration images it accepted {n_acc} detections with precision {precision:.3f} and recall "
            f"{recall:.3f}. Assumes calibration and deployment images are exchangeable (same scenes, objects "
            f"and detector)."
        )
    else:
        rule = {"verified_only": True, "min_detector_score": None}
        best_text = (
            f"the best certifiable precision here is {best:.3f}"
            if best is not None
            else ("no precision can be certified")
        )
        text = (
            f"Not certified: no rule in the family reaches precision {target:.1%} with confidence "
            f"{1 - delta:.0%} on these {n} calibration images; {best_text}. Accept nothing at this target, or "
            f"calibrate on more images, or lower the target for the next calibration set."
        )
    rule["max_per_image"] = family.max_per_image
    return Certificate(
        result.level >= 0, result.level, target, delta, bound, calibration, best, rule, text
    )
