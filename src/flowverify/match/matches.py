"""What every matcher gives the verifier: :class:`Matches`, and the :class:`Matcher` protocol.

A matcher is prepared once per template viewpoint (features cached at enrollment) and then
matches one detection crop against all viewpoints of an object in one call (so a network can
batch them into one forward pass). Register a new matcher in :mod:`flowverify.verify.registry`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class HeadPoints:
    """What a dense matcher with feature products gives the verification head and FFeat, at the
    ``n`` template points it samples (:data:`flowverify.match.layout.HEAD_POINTS` at most).

    ``sample [n] int``: their rows in the :class:`Matches`' points; ``features [n x FEATURE_DIM]
    float32``: the products of template and crop encoder features per level
    (:data:`flowverify.match.layout.FEATURE_CHANNELS`) and the point's confidence; ``inputs
    [n x HEAD_DIM] float32`` or None: the head's inputs (the features and the points' colours);
    ``same [n] float32`` or None: the head's probability that each point landed on the
    template's object (None: the weights have no head).
    """

    sample: np.ndarray
    features: np.ndarray
    inputs: np.ndarray | None = None
    same: np.ndarray | None = None


@dataclass(frozen=True)
class Matches:
    """Correspondences of one template viewpoint with one crop.

    ``template_xy [N x 2] float32``: template pixels (pixel centres at +0.5);
    ``crop_xy [N x 2] float32``: their positions in the crop (crop pixels, may fall outside it);
    ``confidence [N] float32`` or None: the matcher's belief in each pair where it has one
    (FlowMatchNet: probability of being within 3 px at 256-px crop resolution);
    ``stride``: the network level a dense flow comes from (None for sparse matchers);
    ``head``: :class:`HeadPoints`, what a matcher with feature products offers the checks that
    need ``"head"`` (and FFeat), or None;
    ``coarse``: the same viewpoint's matches at the network's coarse level (the head's points
    only) where a refined viewpoint was asked for them, or None.
    """

    template_xy: np.ndarray
    crop_xy: np.ndarray
    confidence: np.ndarray | None = None
    stride: int | None = None
    head: HeadPoints | None = None
    coarse: Matches | None = None

    def __len__(self) -> int:
        return len(self.template_xy)


@runtime_checkable
class Matcher(Protocol):
    """Template viewpoints in, :class:`Matches` per viewpoint out: what every matcher of
    :data:`flowverify.verify.registry.MATCHERS` is (tests check each against this protocol).

    ``head``: the verification head its matches carry per-point probabilities of
    (``Matches.head.same``), or None. A matcher that can rank viewpoints before matching them
    also has ``most_like(prepared, crop, k) -> [indices]`` (``viewpoint_top_k`` reads it; one
    without it matches every viewpoint)."""

    head: Any

    def prepare(self, template: np.ndarray, mask: np.ndarray) -> Any:
        """Cache what the matcher needs of one template viewpoint (RGB ``uint8``, bool mask)."""
        ...

    def match(
        self,
        prepared: Sequence[Any],
        crop: np.ndarray,
        head_only: bool = False,
        rival: bool = False,
    ) -> list[Matches]:
        """One crop (RGB ``uint8``) against prepared viewpoints: one :class:`Matches` each.
        ``head_only``: only what the verification head reads (a matcher without one ignores it);
        ``rival``: the pass is of a rival's viewpoints (a matcher may match fewer of them, those
        most like the crop, and refine them less: only a rival's best viewpoint is asked)."""
        ...


def rivals_refine_fewer(refine_top_k: int | None, rival_refine_top_k: int | None) -> bool:
    """Whether the rivals' passes refine fewer viewpoints than the object's (FRival then compares
    both sides at the coarse level): ``None`` refines all, a rival's ``None`` as many as the object."""
    theirs = refine_top_k if rival_refine_top_k is None else rival_refine_top_k
    return theirs is not None and (refine_top_k is None or theirs < refine_top_k)
