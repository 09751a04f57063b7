"""FFeat (beyond the paper): the encoder features of the template and of the crop agree along the
flow (:func:`flowverify.verify.appearance.feature_score`)."""

from __future__ import annotations

import numpy as np

from flowverify.match.layout import FEATURE_DIM
from flowverify.verify.appearance import feature_score
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs


def score(inputs: ViewInputs) -> float:
    head = inputs.matches.head
    return feature_score(head.features if head is not None else np.zeros((0, FEATURE_DIM)))


CHECK = VerificationCheck(
    name="FFeat",
    score=score,
    needs=frozenset({DENSE}),
    cost=4,
    grid=(0.6, 0.65, 0.7, 0.75, 0.8, 0.85),
)
