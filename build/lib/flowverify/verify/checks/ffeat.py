"""FFeat (beyond the paper): the encoder features of the template and of the crop agree along the
flow (:func:`flowverify.verify.appearance.feature_score`)."""

from __future__ import annotations

import numpy as np

from flowverify.verify.appearance import feature_score
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs


def score(inputs: ViewInputs) -> float:
    return feature_score(inputs.matches.extras.get("point_features", np.zeros((0, 177))))


CHECK = VerificationCheck(
    name="FFeat",
    score=score,
    needs=frozenset({DENSE}),
    cost=4,
    summary="encoder features of template and crop agree along the flow",
    grid=(0.6, 0.65, 0.7, 0.75, 0.8, 0.85),
)
