"""The family of acceptance rules that calibration chooses from, and what each accepts.

A rule accepts a detection when it is in an evaluated class and its key clears a cut:

* levels ``0 .. L-1``: *verified* (passes the pass rule of the given criteria) and detector
  score >= ``t_k``, for the cut grid ``t_0 > t_1 > ...``;
* levels ``L .. 2L-1``: verified, or detector score >= ``t_k``.

so each level is a cut on the re-ranked order (verified first, detector order within) and the
levels are nested from strict to loose. At most ``max_per_image`` detections are accepted per
image (the first in re-ranked order): this bounds each image's loss, which the finite-sample
bounds need, and keeps the acceptance a prefix of the re-ranked order at every level.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.rule import rerank_scores

# 101 cuts evenly spaced in logit between sigmoid(10) = 0.99995 and sigmoid(-10): fixed before
# any data is seen, and fine near 0 and 1 where saturated detectors (TDID: median score 0.27,
# 90th percentile 0.985, 99th 0.9998) put their scores. Scores outside (0, 1) need own cuts.
DEFAULT_CUTS = tuple(float(1.0 / (1.0 + np.exp(-x))) for x in np.linspace(10.0, -10.0, 101))


@dataclass(frozen=True)
class AcceptanceFamily:
    """The nested rules: ``cuts`` (descending detector-score cuts) and ``max_per_image``."""

    cuts: tuple[float, ...] = DEFAULT_CUTS
    max_per_image: int = 10

    def __post_init__(self) -> None:
        if len(self.cuts) < 1 or any(
            b >= a for a, b in zip(self.cuts, self.cuts[1:], strict=False)
        ):
            raise InputError("cuts must be a non-empty, strictly decreasing sequence")
        if self.max_per_image < 1:
            raise InputError(f"max_per_image must be >= 1, got {self.max_per_image}")

    @property
    def num_levels(self) -> int:
        return 2 * len(self.cuts)

    def describe(self, level: int) -> dict:
        """The rule at ``level`` as data: ``{"verified_only", "min_detector_score"}``."""
        n = len(self.cuts)
        return {"verified_only": level < n, "min_detector_score": self.cuts[level % n]}

    def entry_level(self, scores: np.ndarray, passed: np.ndarray) -> np.ndarray:
        """First level ``[N] int`` at which each detection is accepted (``num_levels``: never)."""
        n = len(self.cuts)
        neg = -np.asarray(self.cuts)  # ascending
        # first k with cuts[k] <= score  <=>  first k with -cuts[k] >= -score
        k = np.searchsorted(neg, -np.asarray(scores), side="left")
        return np.where(passed, k, n + k).astype(np.int64)  # k == n means below every cut


def image_positions(image_ids: list, order_key: np.ndarray, eligible: np.ndarray) -> np.ndarray:
    """1-based position of each eligible detection within its image in ``order_key``-descending
    order (ties: file order); 0 for ineligible detections."""
    n = len(image_ids)
    codes = {img: i for i, img in enumerate(dict.fromkeys(image_ids))}
    img = np.asarray([codes[i] for i in image_ids], dtype=np.int64)
    idx = np.flatnonzero(eligible)
    order = idx[np.lexsort((idx, -order_key[idx], img[idx]))]
    pos = np.zeros(n, dtype=np.int64)
    if len(order):
        g = img[order]
        first = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
        counts = np.diff(np.r_[first, len(order)])
        pos[order] = np.arange(len(order)) - np.repeat(first, counts) + 1
    return pos


def apply_rule(
    family: AcceptanceFamily,
    level: int,
    image_ids: list,
    scores: np.ndarray,
    passed: np.ndarray,
    eligible: np.ndarray,
) -> np.ndarray:
    """``[N] bool``: the detections the rule at ``level`` accepts (``level < 0``: none)."""
    if level < 0:
        return np.zeros(len(scores), dtype=bool)
    pos = image_positions(image_ids, rerank_scores(scores, passed), eligible)
    enters = family.entry_level(scores, passed)
    return eligible & (enters <= level) & (pos <= family.max_per_image)
