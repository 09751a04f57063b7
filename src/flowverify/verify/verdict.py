"""One detection's verification, as every decision gives it: :class:`Verdict`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
    # from a decision that gives one (relative-2026): the probability that the detection is right
    probability: float | None = None
    # marked by de-duplication (absolute-2026): another box of its object in its photo is more
    # probable; its probability is its own, and it ranks after every box that is not a duplicate
    duplicate: bool = False
    # the checks not scored, their upper bounds reported instead: the decision's cascade found
    # that no score of theirs could change the verdict (absolute-2026's ``cascade_below``)
    bounded: tuple[str, ...] = ()

    @property
    def verified(self) -> bool:
        """Whether the tests could run (False: box outside or too small for its image, unknown
        object, unreadable image; the reason says which). Failing them is not this: "0 of N
        pass" among verified detections is a result, "none could be verified" is not."""
        return self.best_viewpoint >= 0 or any(len(row) for row in self.scores.values())
